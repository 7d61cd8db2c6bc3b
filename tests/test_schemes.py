"""Every coupling scheme of the registry applies the same policies: the same divergence guard
(message and exit status), progress, and the same summary fields (harness/observe)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from harness import coupling
from harness.cli import main as cli_main
from harness.execution import case as case_run
from harness.execution import planning
from harness.execution.scenario import from_dict
from harness.output.results import CASE_KEYS
from harness.system import errors, paths

SCHEMES = list(coupling.NAMES)


def _plan(tmp_path: Path, scheme: str, **kw):  # noqa: ANN202
    d = {"T": 0.01, "betas": [2.0], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}], **kw}
    (plan,) = planning.make_plans(from_dict(d), tmp_path, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER,
                                  coupling=scheme)
    return plan


def test_the_registry_is_the_list_the_cli_and_the_scenario_accept(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    assert SCHEMES == ["gauss-seidel", "jacobi", "newton"]
    for name in SCHEMES:
        assert coupling.scheme(name).name == name
    with pytest.raises(errors.InputError, match="expected one of gauss-seidel, jacobi, newton"):
        coupling.scheme("runge-kutta")
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"T": 0.01, "step": {"coupling": "runge-kutta"}}))
    assert cli_main(["run", str(spec), "--no-check", "--no-progress", "-o", str(tmp_path / "o")]) == 2
    assert "expected one of gauss-seidel, jacobi, newton" in capsys.readouterr().err


@pytest.mark.parametrize("scheme", SCHEMES)
def test_a_runaway_start_stops_every_scheme_with_the_same_message(tmp_path: Path, capsys, scheme: str) -> None:  # noqa: ANN001
    """q(0) = 1.134 rad above divergence.max_abs_q = 1.1: exit 1 at t = 0 with one message."""
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"T": 0.01, "betas": [2], "cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}],
                                "divergence": {"max_abs_q": 1.1}}))
    rc = cli_main(["run", str(spec), "--coupling", scheme, "--no-check", "--no-progress", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert err.strip().splitlines()[-1] == ("harness: run failed: caption_beta2: diverged at t = 0 s (step 0): "
                                            "|q[1]| = 1.134 rad exceeds the runaway limit 1.1 rad")


def _diverged_at(tmp_path: Path, scheme: str) -> float:
    plan = _plan(tmp_path, scheme, T=1.0, divergence={"max_abs_q": 1.2})
    with pytest.raises(errors.DivergenceError) as exc:
        case_run.simulate(plan)
    msg = str(exc.value)
    m = re.fullmatch(r"caption_beta2: diverged at t = ([0-9.e-]+) s \(step \d+\): \|q\[1\]\| = ([0-9.]+) rad "
                     r"exceeds the runaway limit 1\.2 rad", msg)
    assert m, msg
    assert float(m.group(2)) >= 1.2   # printed to 4 digits
    return float(m.group(1))


def test_a_late_runaway_is_caught_by_every_scheme_at_the_same_time(tmp_path: Path) -> None:
    """q[1] follows q_d[1] (60 -> 80 deg) across 1.2 rad at about 0.64 s: every scheme stops at its
    first row past it. The explicit ones model the loop differently (Jacobi's controller answers a
    step late), so their crossings differ by about a millisecond, not more; Newton's rows are its
    macro steps, tens of ms there, so it stops at most one macro step (the cap, plan.h) after."""
    t = {s: _diverged_at(tmp_path, s) for s in SCHEMES}
    assert 0.5 < t["gauss-seidel"] < 1.0
    assert abs(t["jacobi"] - t["gauss-seidel"]) < 5e-3, t
    cap = _plan(tmp_path, "newton", T=1.0).h
    assert t["gauss-seidel"] - 5e-3 < t["newton"] <= t["gauss-seidel"] + cap, t


@pytest.mark.parametrize("scheme", SCHEMES)
def test_every_scheme_reports_its_progress(tmp_path: Path, scheme: str) -> None:
    plan = _plan(tmp_path, scheme, T=0.05)
    calls: list[float] = []
    case_run.simulate(plan, progress=calls.append)
    assert len(calls) >= 1 and all(c >= 0 for c in calls)
    assert sum(calls) == pytest.approx(plan.n_steps, rel=1e-9)


def test_every_scheme_writes_the_same_summary_fields(tmp_path: Path) -> None:
    keys = {}
    for s in SCHEMES:
        sm = case_run.simulate(_plan(tmp_path, s)).summary
        keys[s] = (set(sm), set(sm["extrema"]), set(sm["counts"]), set(sm["runaway_limits"]))
        assert set(CASE_KEYS) <= keys[s][0]
        assert sm["coupling"] == s and sm["counts"]["plant_steps"] >= 1
    assert keys["jacobi"] == keys["gauss-seidel"] == keys["newton"], keys
