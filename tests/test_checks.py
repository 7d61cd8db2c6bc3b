"""The checks can fail: a broken controller makes `python -m harness check` exit non-zero.

One short scenario (T = 1.2 s, a fast trajectory, beta in {2, 3}, q_tilde(0) = [5, -5] deg and
0) on which the real controller passes every check; then the same scenario with
- a controller FMU rebuilt from its own sources/ with the observer's gain mis-signed, and
- the real controller with gamma_s far too small (gamma_s1..4 = 1e-3, a legal design),
each of which must fail. The full paper run is `./build.sh run` (see README).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCENARIO = {
    "name": "short",
    "description": "a short run on which every check applies",
    "T": 1.2,
    "betas": [2, 3],
    "cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}, {"name": "zero", "q_tilde0_deg": [0, 0]}],
    "trajectory": {"type": "exponential", "q_d0_deg": [60, -45], "q_f_deg": [70, -35], "a": 8.0},
}


def harness(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)


def run_and_check(tmp: Path, scenario: dict, controller: Path | None = None) -> tuple[int, int, str]:
    """(exit of `run --no-check`, exit of `check`, check's output)."""
    spec = tmp / "scenario.json"
    spec.write_text(json.dumps(scenario))
    out = tmp / "results"
    args = ["run", str(spec), "-o", str(out), "--no-check", "--no-progress"]
    if controller is not None:
        args += ["--controller", str(controller)]
    r = harness(*args)
    if r.returncode != 0:
        return r.returncode, r.returncode, r.stderr
    c = harness("check", str(out))
    return r.returncode, c.returncode, c.stdout + c.stderr


def rebuilt_controller(tmp: Path, old: str, new: str) -> Path:
    """dist/oya_controller.fmu rebuilt from its sources/ with one edit in oya_eqs.c."""
    tree = tmp / "fmu"
    with zipfile.ZipFile(ROOT / "dist" / "oya_controller.fmu") as z:
        z.extractall(tree)
    src = tree / "sources" / "oya_eqs.c"
    text = src.read_text()
    assert text.count(old) == 1, f"sabotage target {old!r} not found once in oya_eqs.c"
    src.write_text(text.replace(old, new))
    so = tree / "binaries" / "linux64" / "oya_controller.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", *map(str, sorted((tree / "sources").glob("*.c"))),
                    "-I", str(tree / "sources"), "-lm", "-o", str(so)], check=True)
    fmu = tmp / "oya_controller.fmu"
    with zipfile.ZipFile(fmu, "w") as z:
        for f in sorted(tree.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(tree).as_posix())
    return fmu


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, int, str]:
    return run_and_check(tmp_path_factory.mktemp("good"), SCENARIO)


def test_the_real_controller_passes_every_check(good: tuple[int, int, str]) -> None:
    run_rc, check_rc, text = good
    assert run_rc == 0 and check_rc == 0, text
    for name in ("preconditions (39)", "bound (40)", "Remark 2", "Corollary 1", "monolithic agreement"):
        assert re.search(rf"^  PASS +{re.escape(name)}  ", text, re.M), text
    # Section IV's gains do not satisfy (37): reported, and by default not the exit status, so not FAIL
    assert re.search(r"^  NOT GUARANTEED +Theorem 2 hypotheses \(35\)-\(38\)", text, re.M), text
    assert "observed on these runs, not guaranteed" in text and "FAIL" not in text


def test_a_mis_signed_observer_gain_fails(tmp_path: Path, good: tuple[int, int, str]) -> None:
    assert good[1] == 0
    # observer (15): s_e jumps with q_tilde through +(gamma_e + 1)/beta; flip that sign
    fmu = rebuilt_controller(tmp_path, "w_now[i] = w_prev[i] + c * (qt[i] - qt_prev[i]);",
                             "w_now[i] = w_prev[i] - c * (qt[i] - qt_prev[i]);")
    _, check_rc, text = run_and_check(tmp_path, SCENARIO, fmu)
    assert check_rc != 0, text


def test_a_far_too_small_gamma_s_fails(tmp_path: Path, good: tuple[int, int, str]) -> None:
    assert good[1] == 0
    weak = {**SCENARIO, "controller": {f"gamma_s{i}": 1e-3 for i in range(1, 5)}}
    _, check_rc, text = run_and_check(tmp_path, weak)
    assert check_rc != 0, text
    assert "FAIL" in text, text
