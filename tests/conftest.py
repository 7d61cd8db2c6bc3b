"""Shared fixtures: the FMUs that build.sh packed into dist/, loaded through harness.system.fmu."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable, Iterator

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # shared test modules (textbook.py)

from harness.system.fmu import Fmu, load  # noqa: E402

DIST = ROOT / "dist"
PLANT_FMU = DIST / "rled_plant.fmu"
CONTROLLER_FMU = DIST / "oya_controller.fmu"
PLANT3_FMU = DIST / "rled_plant_fmi3.fmu"          # the FMI 3.0 FMUs
CONTROLLER3_FMU = DIST / "oya_controller_fmi3.fmu"


def _require(path: Path) -> Path:
    if not path.is_file():
        pytest.fail(f"{path} is missing: run ./build.sh first")
    return path


@pytest.fixture(scope="session")
def plant_path() -> Path:
    return _require(PLANT_FMU)


@pytest.fixture(scope="session")
def controller_path() -> Path:
    return _require(CONTROLLER_FMU)


@pytest.fixture(scope="session")
def plant3_path() -> Path:
    return _require(PLANT3_FMU)


@pytest.fixture(scope="session")
def controller3_path() -> Path:
    return _require(CONTROLLER3_FMU)


@pytest.fixture
def make_fmu() -> Iterator[Callable[..., Fmu]]:
    """make_fmu("plant" | "controller", name="...", logging_on=False) -> instantiated Fmu,
    freed at the end of the test."""
    made: list[Fmu] = []

    def factory(kind: str, name: str | None = None, logging_on: bool = False) -> Fmu:
        path = _require({"plant": PLANT_FMU, "controller": CONTROLLER_FMU}[kind])
        f = load(path, name or f"{kind}{len(made)}", logging_on=logging_on)
        made.append(f)
        return f

    yield factory
    for f in made:
        f.free()
