"""Instances of one FMU on one loaded library for the FMU tests, and the error assertions they
share.

`raw_instances` makes harness.system.fmu.Fmu instances (FMI 2.0 or 3.0) that all sit on one
unzip directory chosen by the test (so they share one loaded library, as a tool that instantiates
an FMU twice does), optionally with another GUID or not yet instantiated.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Iterator, Protocol, Sequence

import pytest
from fmpy import extract
from fmpy.fmi1 import FMICallException

from harness.system.fmu import Fmu, load


class FmuLike(Protocol):
    """What the FMU tests use of harness.system.fmu.Fmu (FMI 2.0 or 3.0)."""
    fmi: int

    def get(self, names: Sequence[str]) -> list[float]: ...

    def set(self, values: dict[str, float]) -> None: ...

    def messages(self, min_status: int = 0) -> list[str]: ...



def raw_instances(fmu_path: Path, unzip_dir: Path) -> Iterator[Callable[..., Fmu]]:
    """For a fixture: yields factory(name, guid=None, instantiate=True) -> Fmu, every instance on
    one unzip directory (one loaded library), all freed afterwards."""
    unzip = Path(extract(str(fmu_path), unzipdir=str(unzip_dir)))
    made: list[Fmu] = []

    def factory(name: str, guid: str | None = None, instantiate: bool = True) -> Fmu:
        f = load(fmu_path, name, unzip_dir=unzip, guid=guid, instantiate=instantiate)
        made.append(f)
        return f

    yield factory
    for f in made:
        f.free()


# ---------------------------------------------------------------- error assertions


def fmi_word(f, word: str) -> str:  # noqa: ANN001
    """An FMI 2.0 function name as the FMU of f's version calls it (fmi3_adapter.FMI3_NAMES)."""
    from fmi3_adapter import rename
    return rename(word, f.fmi)


def assert_logged(f: FmuLike, *words: str) -> None:
    """Some error line (so far) contains every word (FMI 2.0 function names: in f's version)."""
    words = tuple(fmi_word(f, w) for w in words)
    errors = f.messages(min_status=3)
    assert any(all(w in m for w in words) for m in errors), f"no error message with {words}: {errors}"


def mentions(message: str, name: str) -> bool:
    """Does the message name the variable (as a whole token: q[1] is not in q_d[1])?"""
    return re.search(r"(?<![\w\[])" + re.escape(name) + r"(?![\w\[])", message) is not None


def expect_error(f, call: Callable[[], object], *words: str) -> None:  # noqa: ANN001 (harness.system.fmu.Fmu)
    """call must return fmi2Error (fmi3Error), with a new error log line that contains every word
    (FMI 2.0 function names: in f's version)."""
    words = tuple(fmi_word(f, w) for w in words)
    n = len(f.log)
    with pytest.raises(FMICallException) as exc:
        call()
    assert exc.value.status == 3, f"expected fmi2Error, got status {exc.value.status}"
    errors = [r.message for r in f.log[n:] if r.status == 3]
    assert errors, "fmi2Error without a log line"
    for w in words:
        assert any(mentions(m, w) for m in errors), f"no error line names {w!r}: {errors}"
