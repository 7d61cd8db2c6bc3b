"""Raw FMI 2.0 access for the FMU tests, and the error assertions they share.

`Raw` is an FMU2Slave on an unzip directory chosen by the test (several instances can share one
loaded library, which harness.system.fmu.load does not do: it unzips every instance separately), with
its own callbacks and log.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol, Sequence

import pytest
from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.fmi2 import calloc as fmpy_calloc, free as fmpy_free


class FmuLike(Protocol):
    slave: FMU2Slave

    def get(self, names: Sequence[str]) -> list[float]: ...

    def set(self, values: dict[str, float]) -> None: ...

    def messages(self, min_status: int = 0) -> list[str]: ...


@dataclass
class Raw:
    """An FMU2Slave on an unzip directory chosen by the test, with its own callbacks and log."""

    slave: FMU2Slave
    vr: dict[str, int]
    log: list[tuple[int, str, str]] = field(default_factory=list)
    callbacks: fmi2CallbackFunctions | None = None
    instantiated: bool = False

    def get(self, names: Sequence[str]) -> list[float]:
        return list(self.slave.getReal([self.vr[n] for n in names]))

    def set(self, values: dict[str, float]) -> None:
        self.slave.setReal([self.vr[n] for n in values], [float(v) for v in values.values()])

    def messages(self, min_status: int = 0) -> list[str]:
        return [m for s, _, m in self.log if s >= min_status]

    def free(self) -> None:
        if self.instantiated:
            self.slave.freeInstance()  # also unloads the library once
        else:
            self.slave.freeLibrary()


def make_callbacks(log: list[tuple[int, str, str]]) -> fmi2CallbackFunctions:
    def logger(env, name, status, category, message):  # noqa: ANN001 (ctypes callback)
        log.append((int(status), (category or b"").decode(), (message or b"").decode().replace("%%", "%")))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy_calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy_free)
    return cb


def raw_instances(fmu_path: Path, md, unzip_dir: Path) -> Iterator[Callable[..., Raw]]:  # noqa: ANN001
    """For a fixture: yields factory(name, guid=None, instantiate=True) -> Raw, every instance on
    one unzip directory (one loaded library), all freed afterwards."""
    unzip = Path(extract(str(fmu_path), unzipdir=str(unzip_dir)))
    made: list[Raw] = []

    def factory(name: str, guid: str | None = None, instantiate: bool = True) -> Raw:
        slave = FMU2Slave(guid=guid or md.guid, unzipDirectory=str(unzip),
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        raw = Raw(slave=slave, vr={v.name: v.valueReference for v in md.modelVariables})
        raw.callbacks = make_callbacks(raw.log)
        made.append(raw)
        if instantiate:
            slave.instantiate(callbacks=raw.callbacks)
            raw.instantiated = True
        return raw

    yield factory
    for raw in made:
        raw.free()


# ---------------------------------------------------------------- error assertions


def fmi_word(f, word: str) -> str:  # noqa: ANN001
    """An FMI 2.0 function name as the FMU of f's version calls it (fmi3_adapter.FMI3_NAMES)."""
    from fmi3_adapter import rename
    return rename(word, getattr(f, "fmi", 2))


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
