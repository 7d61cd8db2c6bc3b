"""Both FMUs stepped from several threads at once, under ThreadSanitizer.

FMI allows instances of one FMU to be used from different threads at the same time (libcosim's
fixed-step algorithm steps its slaves on a worker pool; OMSimulator can too). The fixture builds
both FMUs of both FMI versions with ``build_fmus.py --sanitize thread`` into a pytest tmp folder
(never build/ or dist/) and compiles ``tests/c/threaded_loop.c`` (closed_loop.c's Gauss-Seidel
loop, N pairs of instances in N threads released together) with ``-fsanitize=thread``. A run
passes with no ThreadSanitizer report and every thread's trajectory equal, bit for bit, to a
single-threaded run of the same loop in the same process; a canary (an unsynchronised counter
added by ``--canary``) first proves that a race is reported here. The single-threaded run is
also compared with closed_loop.c on the FMUs of dist/: the sanitizer build computes the same bits.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from fmpy import read_model_description

from harness.system.fmu import fmi_headers

ROOT = Path(__file__).resolve().parents[1]
IDENTS = ("rled_plant", "oya_controller")
THREADS = 4
STEPS, H, EVERY = 4000, 4e-6, 100
TSAN_ENV = {"TSAN_OPTIONS": "halt_on_error=1:exitcode=66:second_deadlock_stack=1"}


def vrs(model_descriptions: list[object]) -> list[str]:
    """The 16 value references the loop takes (closed_loop.c's header), from the model descriptions."""
    out = []
    for md, names in zip(model_descriptions, (["u_P", "q", "I_P"], ["q", "I_P", "q_d", "q_d_dot", "u_P"])):
        vr = {v.name: v.valueReference for v in md.modelVariables}
        out += [str(vr[f"{n}[{i}]"]) for n in names for i in (1, 2)]
    return out


def loop_args(folders: list[Path], fmi: int) -> list[str]:
    """FMI PLANT_LIB PLANT_TOKEN CTRL_LIB CTRL_TOKEN STEPS H EVERY VR... for FMUs extracted in folders."""
    mds = [read_model_description(str(f / "modelDescription.xml")) for f in folders]
    platform = "linux64" if fmi == 2 else "x86_64-linux"
    libs = [str(f / "binaries" / platform / f"{ident}.so") for f, ident in zip(folders, IDENTS)]
    return [str(fmi), libs[0], mds[0].guid, libs[1], mds[1].guid, str(STEPS), repr(H), str(EVERY), *vrs(mds)]


@pytest.fixture(scope="module")
def tsan(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("tsan")
    res = subprocess.run([sys.executable, "-m", "fmu_src.tools.build_fmus", "--sanitize", "thread", "--build",
                          str(tmp / "build"), "--dist", str(tmp / "dist")], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, f"ThreadSanitizer build failed:\n{res.stdout}\n{res.stderr}"
    out = {"tmp": tmp}
    flags = ["-std=c11", "-Wall", "-Wextra", "-Werror", f"-I{fmi_headers()}"]
    for name, extra in (("threaded_loop", ["-O1", "-g", "-fsanitize=thread", "-fno-omit-frame-pointer", "-pthread"]),
                        ("closed_loop", ["-O2"])):
        exe = tmp / name
        res = subprocess.run(["gcc", *flags, *extra, str(ROOT / "tests" / "c" / f"{name}.c"), "-o", str(exe), "-ldl"],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, f"{name}.c does not compile:\n{res.stderr}"
        out[name] = exe
    return out


def folders(tsan: dict[str, Path], fmi: int) -> list[Path]:
    return [tsan["tmp"] / "build" / (i if fmi == 2 else f"{i}_fmi3") / "fmu" for i in IDENTS]


def run_threads(tsan: dict[str, Path], fmi: int, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(tsan["threaded_loop"]), *flags, str(THREADS), *loop_args(folders(tsan, fmi), fmi)],
                          capture_output=True, text=True, timeout=600, env={**os.environ, **TSAN_ENV})


def test_threadsanitizer_reports_a_race_here(tsan):
    r = run_threads(tsan, 2, "--canary")
    assert "WARNING: ThreadSanitizer: data race" in r.stderr and r.returncode == 66, (r.returncode, r.stderr[-2000:])


@pytest.mark.parametrize("fmi", [2, 3])
def test_pairs_in_threads_race_free_and_bitwise_equal_to_one_thread(tsan, fmi, tmp_path):
    r = run_threads(tsan, fmi)
    assert "ThreadSanitizer" not in r.stderr, r.stderr[-4000:]
    assert r.returncode == 0, (r.returncode, r.stdout, r.stderr[-2000:])
    rows = STEPS // EVERY + 1
    assert r.stdout.strip() == (f"{THREADS} threads: {rows} rows each, {THREADS} equal to the single-threaded run, "
                                f"0 differ, 0 failed"), r.stdout
    # the sanitizer build's loop against the shipped FMUs' (closed_loop.c prints every row's bits)
    shipped = []
    for ident in IDENTS:
        d = tmp_path / ident
        with zipfile.ZipFile(ROOT / "dist" / (f"{ident}.fmu" if fmi == 2 else f"{ident}_fmi3.fmu")) as z:
            z.extractall(d)
        shipped.append(d)
    a = subprocess.run([str(tsan["closed_loop"]), *loop_args(shipped, fmi)], capture_output=True, text=True, timeout=300)
    b = subprocess.run([str(tsan["closed_loop"]), *loop_args(folders(tsan, fmi), fmi)], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "LD_PRELOAD": tsan_runtime(), **TSAN_ENV})
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert len(a.stdout.splitlines()) == rows and a.stdout == b.stdout


def tsan_runtime() -> str:
    return subprocess.run(["gcc", "-print-file-name=libtsan.so"], capture_output=True, text=True).stdout.strip()


def test_the_canary_races_only_on_its_counter(tsan):
    """The report names the canary's counter, not an FMU (the race is the driver's own)."""
    r = run_threads(tsan, 2, "--canary")
    assert re.search(r"canary_rows|keep_row", r.stderr), r.stderr[-2000:]
