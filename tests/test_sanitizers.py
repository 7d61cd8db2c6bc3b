"""Hostile callers on sanitizer builds: fuzzing both FMUs, instantiate refusals, leaks.

A fixture, once per test run, builds both FMUs with ``build_fmus.py --sanitize`` (AddressSanitizer +
UndefinedBehaviorSanitizer, ``-fno-sanitize-recover=undefined``) into a pytest tmp folder -- never
into build/ or dist/ -- and compiles the C driver ``tests/c/fmu_fuzz.c`` with gcc ``-std=c99 -Wall
-Wextra -Werror`` and the same sanitizer flags (the sanitizer runtime must live in the executable
that dlopens the sanitized libraries). The driver reads nothing from modelDescription.xml: it gets
the GUID and the variable table (causality, variability, start, min, max) from a small text file
written here from the generated ``<id>_vars.h`` in the FMU's sources/. See the driver's header
comment for what one fuzz case does and which invariants it checks.

Every run has ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 and
UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1; a test fails on a non-zero exit, a driver check
that failed, or any sanitizer report on stderr ("ERROR: AddressSanitizer", "runtime error:",
"LeakSanitizer"). A canary test first proves that each of the three sanitizers reports in this
environment (LeakSanitizer needs ptrace-like stop-the-world support; if it cannot run, the canary
fails instead of the leak test passing silently).

The harness's own C kernels (harness/coupling/kernels/fastloop.c, newton.c) are libraries Python loads
with ctypes: they are built with the same sanitizer flags and the tests that drive them run in a
Python process with the sanitizer runtimes preloaded (leak detection off there: CPython keeps
memory to the end), after a canary library proves that such a process reports.

Options (environment variables):

    FUZZ_CASES=N    fuzz cases per FMU (default 400, a few seconds per FMU). The long run:
                    FUZZ_CASES=20000 .venv/bin/python -m pytest tests/test_sanitizers.py
    FUZZ_SEED=S     base seed (default 1). A failure names seed and case; replay one case with
                    <tmp>/fmu_fuzz --seed S --case K --verbose <tmp>/<id>.meta <tmp>/<other>.meta
    LEAK_CYCLES=N   instantiate/initialise/step/state/free cycles per FMU for the leak test
                    (default 1000).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DRIVER = ROOT / "tests" / "c" / "fmu_fuzz.c"
BUILD_MODULE = "fmu_src.tools.build_fmus"
SAN_FLAGS = ["-fsanitize=address,undefined", "-fno-sanitize-recover=undefined", "-fno-omit-frame-pointer", "-g"]
SAN_ENV = {
    "ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1",
    "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1",
}
SAN_REPORTS = ("ERROR: AddressSanitizer", "runtime error:", "LeakSanitizer")
FMUS = {"plant": "rled_plant", "controller": "oya_controller"}

FUZZ_CASES = int(os.environ.get("FUZZ_CASES", "400"))
FUZZ_SEED = int(os.environ.get("FUZZ_SEED", "1"))
LEAK_CYCLES = int(os.environ.get("LEAK_CYCLES", "1000"))

_ENTRY = re.compile(
    r'\{"((?:[^"\\]|\\.)*)",\s*FMU_(\w+),\s*FMU_(\w+),\s*([^,{}]+),\s*([^,{}]+),\s*([^,{}]+),\s*([01])\s*\}'
)


def write_meta(fmu_dir: Path, ident: str, out: Path) -> Path:
    """The driver's view of one FMU, from the generated C header (not from the XML)."""
    header = (fmu_dir / "sources" / f"{ident}_vars.h").read_text()
    guid = re.search(r'#define MODEL_GUID "([^"]+)"', header).group(1)
    n_vars = int(re.search(r"#define N_VARS (\d+)", header).group(1))
    table = header[header.index("MODEL_VARS[") :]
    rows = _ENTRY.findall(table)
    assert len(rows) == n_vars, f"{ident}_vars.h: parsed {len(rows)} variables, N_VARS = {n_vars}"
    lines = [
        f"so {fmu_dir / 'binaries' / 'linux64' / (ident + '.so')}",
        f"id {ident}",
        f"guid {guid}",
        f"nvars {n_vars}",
    ]
    for name, causality, variability, start, vmin, vmax, positive in rows:
        for token in (start, vmin, vmax):
            float(token.strip())  # the driver's strtod must read what mdgen wrote
        assert " " not in name
        lines.append(f"var {name} {causality} {variability} {start.strip()} {vmin.strip()} {vmax.strip()} {positive}")
    out.write_text("\n".join(lines) + "\n")
    return out


@pytest.fixture(scope="session")
def sanitized(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Both FMUs built with --sanitize, the driver compiled, one meta file per FMU."""
    tmp = tmp_path_factory.mktemp("sanitized")
    res = subprocess.run(
        [sys.executable, "-m", BUILD_MODULE, "--sanitize", "--build", str(tmp / "build"), "--dist", str(tmp / "dist")],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )
    assert res.returncode == 0, f"sanitized build failed:\n{res.stdout}\n{res.stderr}"
    paths: dict[str, Path] = {"tmp": tmp}
    for key, ident in FMUS.items():
        fmu_dir = tmp / "build" / ident / "fmu"
        so = fmu_dir / "binaries" / "linux64" / f"{ident}.so"
        assert so.is_file(), f"{so} was not built"
        paths[key] = write_meta(fmu_dir, ident, tmp / f"{ident}.meta")
    exe = tmp / "fmu_fuzz"
    sources = tmp / "build" / FMUS["plant"] / "fmu" / "sources"  # fmi2FunctionTypes.h, fmu_log_categories.h
    res = subprocess.run(
        ["gcc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", *SAN_FLAGS, f"-I{sources}", str(DRIVER),
         "-o", str(exe), "-ldl", "-lm"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, f"the driver does not compile:\n{res.stdout}\n{res.stderr}"
    paths["exe"] = exe
    return paths


def run_driver(exe: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, **SAN_ENV}
    return subprocess.run([str(exe), *args], capture_output=True, text=True, env=env, timeout=timeout)


def _tail(text: str, n: int = 60) -> str:
    return "\n".join(text.splitlines()[-n:])


def assert_clean(res: subprocess.CompletedProcess, what: str) -> str:
    """No sanitizer report, exit status 0, a summary line with 0 failed; returns the summary."""
    reports = [p for p in SAN_REPORTS if p in res.stderr]
    assert not reports, f"{what}: sanitizer report ({', '.join(reports)}):\n{_tail(res.stderr, 120)}"
    summary = res.stdout.strip().splitlines()[-1] if res.stdout.strip() else ""
    assert res.returncode == 0, (
        f"{what}: exit status {res.returncode}; summary: {summary!r}\nstderr:\n{_tail(res.stderr)}"
    )
    m = re.search(r"(\d+) passed, (\d+) failed", summary)
    assert m and int(m.group(2)) == 0 and int(m.group(1)) > 0, f"{what}: unexpected summary {summary!r}"
    return summary


@pytest.mark.parametrize(
    "canary, report",
    [("asan", "ERROR: AddressSanitizer: heap-buffer-overflow"), ("ubsan", "runtime error:"),
     ("leak", "ERROR: LeakSanitizer: detected memory leaks")],
)
def test_sanitizers_report_here(sanitized: dict[str, Path], canary: str, report: str) -> None:
    """A deliberate bug in the driver is reported: the clean runs below are not clean by blindness."""
    res = run_driver(sanitized["exe"], "--canary", canary, timeout=60)
    assert report in res.stderr, f"no {canary} report (exit {res.returncode}):\n{_tail(res.stderr)}"
    assert res.returncode != 0


@pytest.mark.parametrize("kind", ["plant", "controller"])
def test_instantiate_refuses_bad_arguments(sanitized: dict[str, Path], kind: str) -> None:
    """Wrong GUIDs, model exchange, an invalid type, NULL callbacks, a NULL name: NULL, an error
    message, no crash; and the right arguments still give an instance."""
    other = "controller" if kind == "plant" else "plant"
    res = run_driver(sanitized["exe"], "--refusals", str(sanitized[kind]), str(sanitized[other]), timeout=60)
    assert_clean(res, f"refusals {kind}")


@pytest.mark.parametrize("kind", ["plant", "controller"])
def test_fuzz(sanitized: dict[str, Path], kind: str) -> None:
    """Random legal and illegal FMI call sequences under ASan/UBSan/LSan (see the driver)."""
    other = "controller" if kind == "plant" else "plant"
    res = run_driver(
        sanitized["exe"], "--cases", str(FUZZ_CASES), "--seed", str(FUZZ_SEED),
        str(sanitized[kind]), str(sanitized[other]),
        timeout=max(600.0, 2.0 * FUZZ_CASES),
    )
    summary = assert_clean(res, f"fuzz {kind} (seed {FUZZ_SEED}, {FUZZ_CASES} cases)")
    assert f"{FUZZ_CASES} passed" in summary, summary


def test_no_leaks(sanitized: dict[str, Path]) -> None:
    """LEAK_CYCLES instantiate/setup/init/step/state/free cycles of both FMUs, with the error paths
    (wrong GUID, model exchange, NULL name and callbacks, refused fmi2SetReal, illegal fmi2DoStep,
    corrupted and truncated serialized states, a failing step, free in error mode): zero leaks."""
    res = run_driver(
        sanitized["exe"], "--leak", str(LEAK_CYCLES), str(sanitized["plant"]), str(sanitized["controller"]),
        timeout=max(600.0, 0.5 * LEAK_CYCLES),
    )
    summary = assert_clean(res, f"leak cycles ({LEAK_CYCLES})")
    assert f"{LEAK_CYCLES} cycles" in summary, summary


# ------------------------------------------------------------------ the harness's own C kernels

KERNELS = {"HARNESS_FASTLOOP_LIB": "fastloop.c", "HARNESS_NEWTON_LIB": "newton.c", "HARNESS_CSVTEXT_LIB": "csvtext.c"}
CANARY = """#include <stdlib.h>
int canary(void) { int *p = malloc(4 * sizeof *p); volatile int x = p[4]; free(p); return x; }
"""


def _python_under_sanitizers(tmp_path: Path) -> dict[str, str]:
    """The environment for a Python process with the sanitizer runtimes preloaded (the kernels
    are libraries that Python loads through ctypes) and both kernels built sanitized. Leak
    detection is off: CPython itself keeps memory to the end."""
    from harness.coupling.kernels import build
    env = {**os.environ, "ASAN_OPTIONS": "detect_leaks=0:abort_on_error=1", "UBSAN_OPTIONS": SAN_ENV["UBSAN_OPTIONS"]}
    include = build.write_layout_header(tmp_path).parent
    for var, src in KERNELS.items():
        out = tmp_path / f"{Path(src).stem}_san.so"
        subprocess.run(build.compile_command(build.SRC_DIR / src, out, include, "gcc", SAN_FLAGS), check=True)
        env[var] = str(out)
    libs = [subprocess.run(["gcc", f"-print-file-name={n}"], capture_output=True, text=True).stdout.strip()
            for n in ("libasan.so", "libubsan.so")]
    env["LD_PRELOAD"] = " ".join(libs)
    return env


# the tests of tests/test_newton.py that drive the Newton kernel (nw_run, nw_floor, its error paths)
KERNEL_TESTS = ("c_kernel or kernel_builds or failing_state_save or failing_reference or "
                "(rejected_and_redone_smaller and not python) or rejection_later")


def test_the_harness_kernels_under_asan_and_ubsan(tmp_path: Path) -> None:
    """The C stepping kernel, the Newton kernel and the CSV text kernel, sanitized, run the tests
    that drive them (tests/test_fastpath.py, tests/test_csv_text.py; of tests/test_newton.py those
    that run the C kernel: KERNEL_TESTS,
    not those of the Python loop alone, nor the monolithic comparison: CasADi's plugin loader
    uses RTLD_DEEPBIND, which the sanitizer runtime refuses). A canary library with a heap
    overflow, loaded the same way, first proves that a report would show."""
    env = _python_under_sanitizers(tmp_path)
    canary = tmp_path / "canary.c"
    canary.write_text(CANARY)
    subprocess.run(["gcc", "-O0", *SAN_FLAGS, "-shared", "-fPIC", str(canary), "-o", str(tmp_path / "canary.so")],
                   check=True)
    r = subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(tmp_path / 'canary.so')!r}).canary()"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "ERROR: AddressSanitizer" in r.stderr, "the sanitizer canary did not report"
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_fastpath.py",
                        "tests/test_csv_text.py", "tests/test_newton.py", "-k", f"not test_newton.py or {KERNEL_TESTS}"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=900)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and not any(s in out for s in SAN_REPORTS), out[-3000:]
    assert " passed" in r.stdout
