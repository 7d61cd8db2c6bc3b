"""The co-simulation master on short horizons: coupling order, step limit, divergence, results
format, CSV trajectories, parallel = serial."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
import os
from pathlib import Path

import numpy as np
import pytest

from harness.coupling import limits
from harness.system.plan import CasePlan
from harness.coupling import base
from harness.execution import case as case_run
from harness.system import errors
from harness.observe import observers
from harness.system import pair
from harness.system import paths
from harness.execution import planning
from harness.output import results
from harness.execution import scenario
from harness.execution import sweep
from harness.system import trajectory
from harness.cli import main as cli_main

DEG = math.pi / 180


def _scen(**kw) -> scenario.Scenario:
    d = {"T": 0.01, "betas": [2.0], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}]}
    d.update(kw)
    return scenario.from_dict(d)


def _plans(tmp_path: Path, **kw) -> list[CasePlan]:
    return planning.make_plans(_scen(**kw), tmp_path, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER)


def gains_29(beta: float, L_hat: float = 5.2e-3) -> tuple[float, float, float]:
    """(29) with Section IV's constants, written here independently of the C."""
    g0, b = 1.3, beta
    gs = 63 * g0 * b**2 + 15 * g0 * b + 85 * b + 210
    ge = 3.4 * gs + 0.11 * g0 * b**2 + 12 * g0 * b + 3.1 * b + 150
    gI = 1.7 * gs + 1.3e-3 * ge + 7.6e-3 * b**2 + 0.25 * L_hat * b + 2.5e-2 + 0.39 / gs**2
    return gs, ge, gI


# ----------------------------------------------------------------------------- coupling order

def test_coupling_order_one_step_by_hand(tmp_path, make_fmu):
    """u_P fed to the plant over [t_k, t_k + h) is the controller's output computed from the
    plant's outputs at t_k and q_d(t_k): redo every step by hand with fresh FMU instances."""
    (plan,) = _plans(tmp_path, T=2.5e-5, betas=[2.0])
    assert plan.n_steps == 6
    sim = case_run.simulate(plan, record_every_step=True)
    rows = sim.rows
    col = {c: i for i, c in enumerate(results.COLUMNS)}
    assert rows.shape == (plan.n_steps + 1, len(results.COLUMNS))

    P, C = make_fmu("plant"), make_fmu("controller")
    P.set({"q0[1]": plan.q0[0], "q0[2]": plan.q0[1]})
    P.slave.setupExperiment(startTime=0.0)
    P.slave.enterInitializationMode()
    u_hold = P.get(["u_hold[1]", "u_hold[2]"])
    P.slave.exitInitializationMode()
    C.set({"beta": 2.0, "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
    C.slave.setupExperiment(startTime=0.0)
    C.slave.enterInitializationMode()
    ref = trajectory.from_spec(scenario.DEFAULTS["trajectory"])
    h = plan.h

    def inputs(t: float) -> dict[str, float]:
        q = P.get(["q[1]", "q[2]", "I_P[1]", "I_P[2]"])
        qd, qdd = ref(t)
        return {"q[1]": q[0], "q[2]": q[1], "I_P[1]": q[2], "I_P[2]": q[3], "q_d[1]": qd[0], "q_d[2]": qd[1],
                "q_d_dot[1]": qdd[0], "q_d_dot[2]": qdd[1]}

    C.set(inputs(0.0))
    C.slave.exitInitializationMode()
    for k in range(plan.n_steps + 1):
        t = k * h
        C.set(inputs(t))
        u = C.get(["u_P[1]", "u_P[2]"])
        y = P.get(["q[1]", "q[2]", "I_P[1]", "I_P[2]"])
        assert rows[k, col["t"]] == t
        assert [rows[k, col["q[1]"]], rows[k, col["q[2]"]], rows[k, col["I_P[1]"]], rows[k, col["I_P[2]"]]] == y
        assert [rows[k, col["u_P[1]"]], rows[k, col["u_P[2]"]]] == u  # bitwise: same order, same values
        if k == plan.n_steps:
            break
        P.set({"u_P[1]": u[0], "u_P[2]": u[1]})
        C.slave.doStep(t, h)
        P.slave.doStep(t, h)
    # the test can tell the orders apart: a Jacobi master would apply u(t_{k-1}) over step k
    assert rows[1, col["u_P[1]"]] != rows[0, col["u_P[1]"]]
    # the currents respond to u(t_0) within the first step
    assert rows[1, col["I_P[1]"]] != rows[0, col["I_P[1]"]]


def test_declared_dependencies_give_the_order(make_fmu):
    P, C = make_fmu("plant"), make_fmu("controller")
    assert pair.feedthrough(P, ("q[1]", "q[2]", "I_P[1]", "I_P[2]")) == set()
    assert pair.feedthrough(C, ("u_P[1]", "u_P[2]")) >= {"q[1]", "q[2]", "I_P[1]", "I_P[2]"}
    assert pair.coupling_order(P, C) == ("plant", "controller")


# ----------------------------------------------------------------------------------- step size

@pytest.mark.parametrize("beta", [2.0, 4.0, 10.0])
def test_h_lim_against_the_formula(tmp_path, beta):
    (plan,) = _plans(tmp_path, T=0.001, betas=[beta])
    gs, ge, gI = gains_29(beta)
    L, R = 6.24e-3, 2.4  # the true plant's, both joints
    expected = (L / R) * math.log((gI + R) / (gI - R))
    assert plan.gamma_I == pytest.approx(gI, rel=1e-12)
    assert plan.h_lim == pytest.approx(expected, rel=1e-12)
    assert {2.0: 9.8e-6, 4.0: 3.78e-6, 10.0: 7.75e-7}[beta] == pytest.approx(plan.h_lim, rel=2e-3)
    # default: 0.5 h_lim rounded down so that T / h is an integer
    n = math.ceil(0.001 / (0.5 * expected))
    assert plan.n_steps == n and plan.h == 0.001 / n and plan.h <= 0.5 * expected


def test_h_limit_per_joint_and_without_limit():
    assert limits.h_limit([1e-3, 2e-3], [1.0, 1.0], 100.0) == pytest.approx(1e-3 * math.log(101 / 99))
    assert limits.h_limit([1e-3, 1e-3], [2.0, 1.0], 1.5) == pytest.approx(1e-3 * math.log(2.5 / 0.5))
    assert limits.h_limit([1e-3], [2.0], 2.0) == math.inf
    h, n, _ = base.choose_step(1.0, math.inf, None, 0.5, False)
    assert h == base.DEFAULT_H_NO_LIMIT and n == 10000


def test_requested_step_above_the_limit_is_refused():
    with pytest.raises(errors.InputError) as e:
        base.choose_step(0.01, 9.805e-6, 2e-5, 0.5, False, "x")
    assert "2e-05" in str(e.value) and "9.805e-06" in str(e.value)
    h, n, note = base.choose_step(0.01, 9.805e-6, 3e-6, 0.5, False)
    assert n == 3334 and h == 0.01 / 3334 and "rounded down" in note
    h, n, _ = base.choose_step(0.01, 9.805e-6, 2e-5, 0.5, True)
    assert n == 500


# ---------------------------------------------------------------------------------- divergence

def test_divergence_is_detected(tmp_path):
    (plan,) = _plans(tmp_path, T=0.005, step={"h_fraction": 3.0, "allow_unstable": True})
    assert plan.h > 2.9 * plan.h_lim
    with pytest.raises(errors.DivergenceError) as e:
        case_run.simulate(plan)
    msg = str(e.value)
    assert "diverged at t = " in msg and "\n" not in msg
    assert "I_P" in msg or "u_P" in msg or "not finite" in msg
    assert "x h_lim" in msg


def test_divergence_from_the_cli_leaves_no_summary(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli_main(["paper", "--T", "0.01", "--betas", "2", "--cases", "caption", "--no-check",
                     "--no-progress", "-o", str(out)]) == 0
    assert (out / "summary.json").is_file()
    capsys.readouterr()
    rc = cli_main(["paper", "--T", "0.01", "--betas", "2", "--cases", "caption", "--no-check", "--no-progress",
                   "--h-fraction", "3", "--allow-unstable-step", "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    # one line for the failure, after the controller FMU's own warning (h above its h_lim_hat)
    *before, last = err.splitlines()
    assert "diverged at t = " in last and "h_lim_hat" in last
    assert len(before) == 1 and before[0].startswith("harness: warning: ") and "h_lim_hat" in before[0]
    assert not (out / "summary.json").exists()  # the old complete summary is gone too
    assert not list(out.glob(".*.tmp"))
    with pytest.raises(results.ResultsError):
        results.read_results(out)


# ------------------------------------------------------------------------------------- results

def test_results_round_trip(tmp_path, capsys, make_fmu):
    out = tmp_path / "res"
    assert cli_main(["paper", "--T", "0.005", "--betas", "2,4", "--cases", "caption,zero", "--no-check",
                     "--jobs", "1", "--no-progress", "-o", str(out)]) == 0
    r = results.read_results(out)
    doc = json.loads((out / "summary.json").read_text())
    assert doc["complete"] is True and doc["scenario"]["T"] == 0.005 and doc["scenario"]["betas"] == [2.0, 4.0]
    assert [c.name for c in r.cases] == ["caption_beta2", "caption_beta4", "zero_beta2", "zero_beta4"]
    P, C = make_fmu("plant"), make_fmu("controller")
    for c, raw in zip(r.cases, doc["cases"]):
        assert c.csv == f"{c.name}.csv" and c.T == 0.005 and c.n_steps * c.h == pytest.approx(0.005, rel=1e-12)
        assert set(c.plant_parameters) == set(pair.parameter_names(P))
        assert set(pair.parameter_names(C)) <= set(c.controller_parameters)
        for k in ("gamma_s", "gamma_e", "gamma_I", "rho_Pm_hat"):
            assert c.controller_parameters[k] > 0
        assert c.controller_parameters["beta"] == c.beta
        assert c.controller_parameters["u_bar[1]"] == raw["u_bar"][0]
        d = c.data
        assert list(d) == list(results.COLUMNS)
        # CSV floats read back exactly: the recomputed norm equals the stored one bitwise
        e1, e2 = d["q[1]"] - d["q_d[1]"], d["q[2]"] - d["q_d[2]"]
        assert np.array_equal(np.sqrt(e1 * e1 + e2 * e2), d["q_tilde_norm"])
        assert d["t"][0] == 0.0 and d["t"][-1] == c.n_steps * c.h
        ex = c.extrema
        assert ex["max_q_tilde_norm"] >= d["q_tilde_norm"].max()
        assert ex["q_tilde_norm_T"] == d["q_tilde_norm"][-1]
        assert ex["peak_abs_u_P"][0] >= np.abs(d["u_P[1]"]).max()
        assert ex["peak_abs_I_P"][1] >= np.abs(d["I_P[2]"]).max()
        np.testing.assert_allclose(c.q0, np.add(c.q_d0, np.radians(c.q_tilde0_deg)), rtol=0, atol=1e-15)
        qd, qdd = c.reference().evaluate(d["t"])
        assert np.array_equal(qd[:, 0], d["q_d[1]"]) and np.array_equal(qdd[:, 1], d["q_d_dot[2]"])
    # a summary marked incomplete is refused
    doc["complete"] = False
    (out / "summary.json").write_text(json.dumps(doc))
    with pytest.raises(results.ResultsError, match="not complete"):
        results.read_results(out)


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "a.csv"
    results.atomic_write_text(p, "old\n")

    def boom(src, dst):  # noqa: ANN001
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        results.atomic_write_text(p, "new\n")
    assert p.read_text() == "old\n"
    assert [q.name for q in tmp_path.iterdir()] == ["a.csv"]


def test_csv_text_round_trips_bitwise():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((5, len(results.COLUMNS))) * 10.0 ** rng.integers(-12, 12, (5, len(results.COLUMNS)))
    text = results.csv_text(a)
    back = np.loadtxt(text.splitlines()[1:], delimiter=",")
    assert np.array_equal(a, back)


# ---------------------------------------------------------------------------------- trajectory

def _write_traj(path: Path, t: np.ndarray, ref: trajectory.Trajectory, velocity: bool) -> None:
    qd, qdd = ref.evaluate(t)
    cols = ["t", "q_d[1]", "q_d[2]"] + (["q_d_dot[1]", "q_d_dot[2]"] if velocity else [])
    data = np.column_stack([t, qd] + ([qdd] if velocity else []))
    path.write_text(",".join(cols) + "\n" + "\n".join(",".join(map(repr, r)) for r in data.tolist()) + "\n")


@pytest.mark.parametrize("velocity", [False, True])
def test_csv_trajectory_matches_the_formula(tmp_path, velocity):
    ref = trajectory.from_spec(scenario.DEFAULTS["trajectory"])
    t = np.linspace(0.0, 3.0, 601)
    f = tmp_path / "traj.csv"
    _write_traj(f, t, ref, velocity)
    csvt = trajectory.CsvTrajectory(f)
    tt = np.linspace(0.0, 3.0, 5001)
    a, ad = ref.evaluate(tt)
    b, bd = csvt.evaluate(tt)
    assert np.max(np.abs(a - b)) < 1e-8
    assert np.max(np.abs(ad - bd)) < 1e-5
    # held after the end
    late, late_d = csvt.evaluate(np.array([3.0, 4.0, 100.0]))
    assert np.array_equal(late[1], late[0]) and np.array_equal(late[2], late[0])
    assert np.all(late_d[1:] == 0.0)
    assert csvt.describe()["has_velocity"] is velocity


def test_point_is_evaluate_at_one_time(tmp_path):
    """point() (the Newton master's per-attempt values): the exponential's math.exp formula
    within a few ulps of evaluate()'s numpy one; a CSV trajectory's is evaluate() itself."""
    ref = trajectory.from_spec(scenario.DEFAULTS["trajectory"])
    t = np.concatenate([[0.0, 1e-9, 1e-6], np.linspace(0.0, 6.0, 2001)])
    qd, qdd = ref.evaluate(t)
    want = np.hstack([qd, qdd])
    got = np.array([ref.point(float(x)) for x in t])
    assert np.all(np.abs(got - want) <= 4 * np.spacing(np.abs(want)))
    assert got[0, 2] == got[0, 3] == 0.0 and np.array_equal(got[0, :2], ref.q_d0)
    f = tmp_path / "traj.csv"
    _write_traj(f, np.linspace(0.0, 3.0, 61), ref, False)
    csvt = trajectory.CsvTrajectory(f)
    b, bd = csvt.evaluate(t)
    assert np.array_equal(np.array([csvt.point(float(x)) for x in t]), np.hstack([b, bd]))


@pytest.mark.parametrize("text,msg", [
    ("t,q_d[1]\n0,1\n1,2\n", "header"),
    ("t,q_d[1],q_d[2]\n0.1,1,2\n1,2,3\n", "start at 0"),
    ("t,q_d[1],q_d[2]\n0,1,2\n1,2,3\n0.5,1,1\n", "increase"),
    ("t,q_d[1],q_d[2]\n0,1,2\n1,nan,3\n", "NaN"),
    ("t,q_d[1],q_d[2],q_d_dot[1]\n0,1,2,0\n1,2,3,0\n", "both"),
])
def test_csv_trajectory_errors(tmp_path, text, msg):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(trajectory.TrajectoryError, match=msg):
        trajectory.CsvTrajectory(f)


def test_run_with_a_csv_trajectory(tmp_path, capsys):
    ref = trajectory.from_spec(scenario.DEFAULTS["trajectory"])
    _write_traj(tmp_path / "ref.csv", np.linspace(0.0, 0.01, 11), ref, False)
    sc = tmp_path / "s.json"
    sc.write_text(json.dumps({"name": "csvref", "T": 0.004, "betas": [2],
                              "cases": [{"name": "c", "q_tilde0_deg": [1, -1]}],
                              "trajectory": {"type": "csv", "path": "ref.csv"}}))
    out = tmp_path / "out"
    assert cli_main(["run", str(sc), "--no-check", "--no-progress", "-o", str(out)]) == 0
    r = results.read_results(out)
    (c,) = r.cases
    assert c.trajectory["type"] == "csv" and c.trajectory["file"] == "trajectory.csv"
    assert (out / "trajectory.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    d = c.data
    qd, _ = c.reference().evaluate(d["t"])
    assert np.array_equal(qd[:, 1], d["q_d[2]"])
    np.testing.assert_allclose(c.q_d0, ref(0.0)[0], atol=1e-15)
    np.testing.assert_allclose(d["q[1]"][0] - d["q_d[1]"][0], DEG, rtol=1e-12)


# --------------------------------------------------------------------------- parallel = serial

def test_parallel_sweep_equals_serial_bitwise(tmp_path):
    outs = {}
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}"
        out.mkdir()
        plans = planning.make_plans(_scen(T=0.004, betas=[2.0, 4.0]), out, paths.DEFAULT_PLANT,
                                  paths.DEFAULT_CONTROLLER)
        summ = sweep.run_sweep(plans, jobs=jobs, progress=False)
        outs[jobs] = (out, summ)
    (o1, s1), (o2, s2) = outs[1], outs[2]
    assert [s["name"] for s in s1] == [s["name"] for s in s2] == ["caption_beta2", "caption_beta4"]
    for a, b in zip(s1, s2):
        assert a["extrema"] == b["extrema"]
        assert (o1 / a["csv"]).read_bytes() == (o2 / b["csv"]).read_bytes()
        assert a["controller_parameters"] == b["controller_parameters"]


def test_rows_handed_over_by_the_sweep_are_the_csvs_numbers_bitwise(tmp_path):
    from harness.output.results import read_csv
    from harness.system.layout import COLUMNS
    for jobs in (1, 2):
        out = tmp_path / f"j{jobs}"
        out.mkdir()
        plans = planning.make_plans(_scen(T=0.004, betas=[2.0, 4.0]), out, paths.DEFAULT_PLANT,
                                    paths.DEFAULT_CONTROLLER)
        rows: dict = {}
        summ = sweep.run_sweep(plans, jobs=jobs, progress=False, rows=rows)
        assert sorted(rows) == sorted(s["name"] for s in summ)
        for s in summ:
            on_disk = read_csv(out / s["csv"])
            got = rows[s["name"]]
            assert got.shape == (s["rows"], len(COLUMNS))
            for i, name in enumerate(COLUMNS):
                assert got[:, i].tobytes() == on_disk[name].tobytes(), (s["name"], name)


def test_interrupt_names_what_finished(tmp_path, monkeypatch, capsys):
    calls = []
    real = sweep.run_case

    def run_case(plan, progress=None):  # noqa: ANN001
        if calls:
            raise KeyboardInterrupt
        calls.append(plan.name)
        return real(plan, progress)

    monkeypatch.setattr(sweep, "run_case", run_case)
    rc = cli_main(["paper", "--T", "0.002", "--betas", "2,4", "--cases", "zero", "--jobs", "1", "--no-check",
                   "--no-progress", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 130
    assert "finished zero_beta2" in err and "not finished zero_beta4" in err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_recording_grid():
    k = observers.log_indices(10**6, 100)
    assert k[0] == 1 and k[-1] == 10**6 and np.all(np.diff(k) > 0)
    assert 400 <= len(k) <= 601  # duplicates among the first integers merge
    assert observers.log_indices(1, 100).tolist() == [1]
    assert observers.log_indices(10**6, 0).size == 0
    # stride: at most max_rows rows and at least every max_dt
    assert observers.recording_stride(5.0, 4.9e-6, 10000, 1e-3) == 102
    assert observers.recording_stride(0.01, 4.9e-6, 10000, 1e-3) == 1
    assert observers.recording_stride(100.0, 1e-5, 10000, 1e-3) == 100


def test_recorded_rows_resolve_the_start(tmp_path):
    (plan,) = _plans(tmp_path, T=0.02, recording={"max_rows": 10, "log_per_decade": 20})
    sim = case_run.simulate(plan)
    t = sim.rows[:, 0]
    assert t[0] == 0.0 and t[1] == plan.h and t[-1] == plan.n_steps * plan.h
    assert np.all(np.diff(t) > 0)
    k = np.round(t / plan.h).astype(int)
    expect = set(range(0, plan.n_steps + 1, plan.stride)) | set(observers.log_indices(plan.n_steps, 20).tolist()) \
        | {plan.n_steps}
    assert set(k.tolist()) == expect


@dataclass
class FakePlan:   # what the sweep reads of a plan (module level: the workers unpickle it)
    index: int
    name: str
    n_steps: int
    coupling: str = "gauss-seidel"   # (its steps are steps: the bar shows a rate)


def test_the_parallel_sweeps_progress_reaches_every_step(monkeypatch):
    """A worker's last steps travel with its result, and the queue is drained once the workers
    have exited: the bar closes at 100 % and a finished case's steps are counted when it is
    reported (the result can arrive before the progress queue's feeder thread sends a put)."""
    import time

    from harness.observe import progress as progress_mod

    def fake_run_case(plan, progress, kept=None):  # noqa: ANN001, ANN202
        for _ in range(plan.n_steps // 1000):
            progress(1000)
        time.sleep(0.02 + 0.005 * plan.index)
        return {"name": plan.name, "wall_s": 0.0}

    seen: list[tuple[str, int, int]] = []

    class Recorded(progress_mod.Progress):
        def case_done(self, name: str, wall_s: float | None = None) -> None:
            seen.append(("case", self.done, self.cases_done + 1))
            super().case_done(name, wall_s)

        def close(self) -> None:
            seen.append(("close", self.done, self.total))
            super().close()

    monkeypatch.setattr(sweep, "run_case", fake_run_case)
    monkeypatch.setattr(sweep, "Progress", Recorded)
    for _ in range(5):
        seen.clear()
        sweep.run_sweep([FakePlan(i, f"c{i}", 100_000) for i in range(8)], jobs=4, progress=False)
        assert seen[-1] == ("close", 800_000, 800_000)
        assert all(done >= 100_000 * n for kind, done, n in seen[:-1])


def test_a_worker_that_dies_mid_case_ends_the_sweep_with_one_error(monkeypatch):
    """multiprocessing's pool replaces a dead worker and would wait for its case for ever: the
    sweep notices the worker is gone and raises RunError naming the case, within seconds."""
    import time

    def fake_run_case(plan, progress, kept=None):  # noqa: ANN001, ANN202
        time.sleep(0.05)
        if plan.index == 3:
            os._exit(7)   # a crash in an FMU's code, or a kill
        return {"name": plan.name, "wall_s": 0.0}

    def hung(signum, frame):  # noqa: ANN001, ANN202 (a regression must fail, not hang the suite)
        raise TimeoutError("the sweep still waits for the dead worker's case")

    import signal
    monkeypatch.setattr(sweep, "run_case", fake_run_case)
    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(30)
    try:
        with pytest.raises(errors.RunError, match=r"c3: its worker process \(pid \d+\) died"):
            sweep.run_sweep([FakePlan(i, f"c{i}", 1000) for i in range(6)], jobs=2, progress=False)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
