"""Where the project's files are: the repository root and the FMUs build.sh packs into dist/.

Run from a clone (or installed with ``pip install -e .``) the harness uses the clone's dist/,
build/kernel/ and results/. Installed from a wheel (``pip install .``) it uses the FMUs the wheel
carries (``harness/fmus/``, copied from the clone's dist/ when the wheel is built), builds its C
kernels on first use into ``$XDG_CACHE_HOME/rled-fmu/kernel`` (``~/.cache/...``) and writes results
under the current folder. ``RLED_FMU_DIST`` names another folder of FMUs.

``DEFAULT_FMUS`` are the plant and controller FMUs of each FMI version (2: dist/rled_plant.fmu,
dist/oya_controller.fmu; 3: dist/*_fmi3.fmu); ``add_fmu_arguments`` gives a command the options
``--fmi``, ``--plant``, ``--controller`` that choose them, and ``resolve_fmu_arguments`` fills in
the paths (harness/cli.py calls it for every command that has them).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# a clone has the FMUs' interfaces beside the harness; an installed wheel has the harness alone
IN_CLONE = (ROOT / "modelDescription").is_dir()
PACKAGED_FMUS = Path(__file__).resolve().parents[1] / "fmus"


def _cache() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rled-fmu"


DIST = Path(os.environ["RLED_FMU_DIST"]) if os.environ.get("RLED_FMU_DIST") else \
    ROOT / "dist" if IN_CLONE else PACKAGED_FMUS
DEFAULT_PLANT = DIST / "rled_plant.fmu"
DEFAULT_CONTROLLER = DIST / "oya_controller.fmu"
DEFAULT_PLANT3 = DIST / "rled_plant_fmi3.fmu"
DEFAULT_CONTROLLER3 = DIST / "oya_controller_fmi3.fmu"
DEFAULT_FMUS = {2: (DEFAULT_PLANT, DEFAULT_CONTROLLER), 3: (DEFAULT_PLANT3, DEFAULT_CONTROLLER3)}
KERNEL_BUILD = ROOT / "build" / "kernel" if IN_CLONE else _cache() / "kernel"
RESULTS = ROOT / "results" if IN_CLONE else Path("results").absolute()


def add_fmu_arguments(parser: argparse.ArgumentParser) -> None:
    """--fmi {2,3}, --plant PATH, --controller PATH (resolve_fmu_arguments fills in the paths)."""
    parser.add_argument("--fmi", type=int, choices=sorted(DEFAULT_FMUS), default=2,
                        help="FMI version of the default FMUs: 2 (dist/rled_plant.fmu, dist/oya_controller.fmu, "
                             "the default) or 3 (dist/rled_plant_fmi3.fmu, dist/oya_controller_fmi3.fmu); "
                             "--plant and --controller override either default with an FMU of either version "
                             "(a mixed pair runs too)")
    parser.add_argument("--plant", metavar="PATH",
                        help="plant FMU, FMI 2.0 or 3.0 (default: dist/rled_plant.fmu; with --fmi 3 "
                             "dist/rled_plant_fmi3.fmu)")
    parser.add_argument("--controller", metavar="PATH",
                        help="controller FMU, FMI 2.0 or 3.0 (default: dist/oya_controller.fmu; with --fmi 3 "
                             "dist/oya_controller_fmi3.fmu)")


def resolve_fmu_arguments(args: argparse.Namespace) -> None:
    """args.plant, args.controller: as given, else the defaults of args.fmi (as text)."""
    plant, controller = DEFAULT_FMUS[getattr(args, "fmi", None) or 2]
    if getattr(args, "plant", None) is None:
        args.plant = str(plant)
    if getattr(args, "controller", None) is None:
        args.controller = str(controller)
