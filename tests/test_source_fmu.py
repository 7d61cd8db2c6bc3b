"""Source FMUs: with their binaries deleted, both FMUs rebuild from their own sources/ (with
`fmpy compile`, which drives CMake from the <SourceFiles> of modelDescription.xml, and with the
documented `gcc -shared -fPIC sources/*.c -Isources -lm`), and a short closed-loop run through
the harness's command line gives CSV files identical byte for byte to the run with dist/'s FMUs."""
from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from harness.system import paths

VENV_BIN = Path(sys.executable).parent
RUN = ["paper", "--T", "0.005", "--betas", "2", "--cases", "caption", "--no-check", "--no-progress"]
IDS = {"plant": "rled_plant", "controller": "oya_controller"}


def strip_binaries(src: Path, dst: Path) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            if not item.filename.startswith("binaries/"):
                zout.writestr(item, zin.read(item.filename))
    with zipfile.ZipFile(dst) as z:
        assert not [n for n in z.namelist() if n.startswith("binaries/")]
        assert any(n.startswith("sources/") for n in z.namelist())


def harness_run(out: Path, plant: Path, controller: Path) -> bytes:
    proc = subprocess.run([sys.executable, "-m", "harness", *RUN, "--plant", str(plant), "--controller",
                           str(controller), "-o", str(out)], cwd=paths.ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    return (out / "caption_beta2.csv").read_bytes()


@pytest.fixture(scope="module")
def dist_csv(tmp_path_factory) -> bytes:
    return harness_run(tmp_path_factory.mktemp("dist_run"), paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER)


def test_fmpy_compile_rebuilds_both_fmus_with_identical_results(tmp_path, dist_csv):
    if shutil.which("cmake") is None:
        pytest.fail("fmpy compile needs cmake on PATH (it generates a CMake project from <SourceFiles>)")
    rebuilt = {}
    for kind, mid in IDS.items():
        fmu = tmp_path / f"{mid}.fmu"
        strip_binaries(paths.ROOT / "dist" / f"{mid}.fmu", fmu)
        proc = subprocess.run([str(VENV_BIN / "fmpy"), "compile", str(fmu)], capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        with zipfile.ZipFile(fmu) as z:
            assert f"binaries/linux64/{mid}.so" in z.namelist()
        rebuilt[kind] = fmu
    assert harness_run(tmp_path / "out", rebuilt["plant"], rebuilt["controller"]) == dist_csv


def test_documented_gcc_command_rebuilds_both_fmus_with_identical_results(tmp_path, dist_csv):
    """README / docs/fmi.md: gcc -shared -fPIC sources/*.c -Isources -lm (no optimisation flag)."""
    rebuilt = {}
    for kind, mid in IDS.items():
        src = tmp_path / f"{mid}_src"
        with zipfile.ZipFile(paths.ROOT / "dist" / f"{mid}.fmu") as z:
            z.extractall(src)
        shutil.rmtree(src / "binaries")
        (src / "binaries" / "linux64").mkdir(parents=True)
        sources = sorted(str(p.relative_to(src)) for p in (src / "sources").glob("*.c"))
        proc = subprocess.run(["gcc", "-shared", "-fPIC", *sources, "-Isources", "-lm",
                               "-o", f"binaries/linux64/{mid}.so"], cwd=src, capture_output=True, text=True,
                              timeout=300)
        assert proc.returncode == 0, proc.stderr
        fmu = tmp_path / f"{mid}.fmu"
        with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(src.rglob("*")):
                if p.is_file():
                    z.write(p, str(p.relative_to(src)))
        rebuilt[kind] = fmu
    assert harness_run(tmp_path / "out", rebuilt["plant"], rebuilt["controller"]) == dist_csv
