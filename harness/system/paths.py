"""Where the project's files are: the repository root and the FMUs build.sh packs into dist/."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DIST = ROOT / "dist"
DEFAULT_PLANT = DIST / "rled_plant.fmu"
DEFAULT_CONTROLLER = DIST / "oya_controller.fmu"
KERNEL_BUILD = ROOT / "build" / "kernel"
