"""The strong-coupling (Newton) master: exact Hermite input, bitwise rollback, step policy, and
agreement with the monolithic solution at macro steps hundreds of times h_lim."""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi2 import FMU2Slave

from harness.system.plan import CasePlan
from harness.execution import case as case_run
from harness.system import errors
from harness.system import pair
from harness.system import paths
from harness.execution import planning
from harness.paper import monolithic
from harness.coupling import newton
from harness.coupling.kernels import newton as newton_kernel
from harness.execution.scenario import load_scenario

MULT = 300.0  # macro step / h_lim
from harness.coupling.kernels import build as kernel_build
from harness.observe import observers


def simulate(plan, h_first: float, h_max: float, record_every_step: bool = False) -> case_run.Simulated:  # noqa: ANN001
    """One Newton case with the given first and longest macro step (the scheme's step options)."""
    plan.coupling, plan.h = "newton", h_max
    plan.options = {**plan.options, "h_first": h_first}
    return case_run.simulate(plan, record_every_step=record_every_step)


def plans(tmp: Path, T: float, betas: list[float], cases: list[str], loop: str = "c") -> list[CasePlan]:
    sc = load_scenario(None)
    sc.data["T"] = T
    sc.data["betas"] = betas
    sc.data["cases"] = [c for c in sc.data["cases"] if c["name"] in cases]
    return planning.make_plans(sc, tmp, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER, loop=loop)


def test_hermite_derivatives_reproduce_a_cubic() -> None:
    c = np.array([[0.3, -1.2, 4.0, -7.0], [1.1, 0.4, -2.5, 3.0]])  # coefficients of 1, t, t^2, t^3
    H = 0.37

    def y(t: float) -> np.ndarray:
        return c[:, 0] + c[:, 1] * t + c[:, 2] * t**2 + c[:, 3] * t**3

    def v(t: float) -> np.ndarray:
        return c[:, 1] + 2 * c[:, 2] * t + 3 * c[:, 3] * t**2

    d = newton.hermite_derivatives(y(0.0), v(0.0), y(H), v(H), H)
    assert np.allclose(d, np.column_stack([c[:, 1], 2 * c[:, 2], 6 * c[:, 3]]), rtol=1e-12, atol=1e-12)


def test_the_newton_master_matches_the_monolithic_solution(tmp_path: Path) -> None:
    for plan in plans(tmp_path, 0.6, [2.0], ["zero", "caption"]):
        sim = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
        rows = sim.rows
        t, qt = rows[:, 0], rows[:, 5:7] - rows[:, 1:3]
        mono = monolithic.simulate(sim.summary["plant_parameters"], sim.summary["controller_parameters"],
                                   np.array(plan.q0), plan.make_trajectory(), t)
        err = np.max(np.linalg.norm(qt - mono["q_tilde"], axis=1))
        assert err <= 0.01 * np.max(np.linalg.norm(mono["q_tilde"], axis=1)), plan.name
        c = sim.summary["counts"]
        # far fewer plant steps than the explicit master at its default step
        assert c["plant_steps"] * 50 < plan.n_steps, c


def test_a_rolled_back_macro_step_redone_is_bitwise_identical(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    cp = pair.initialise(plan, "_rb")
    nm = newton.NewtonMaster(cp, plan.make_trajectory())
    try:
        y = nm.plant_outputs()
        qd, qdd = nm.traj(0.0)
        nm.C.slave.setReal(nm.c_in, [*y[2:4], *y[4:6], *qd, *qdd])
        u = np.array(nm.C.slave.getReal(nm.c_out))[:2]
        H = 20 * plan.h_lim
        keep = newton.FmuState(nm.P), newton.FmuState(nm.C)
        for s in keep:
            s.save()
        first = nm.macro_step(0.0, H, u.copy(), y)
        for s in keep:
            s.restore()
        second = nm.macro_step(0.0, H, u.copy(), y)
        assert first is not None and second is not None
        for a, b in zip(first, second):
            assert np.array_equal(a, b)
        for s in keep:
            s.free()
    finally:
        nm.free()
        cp.free()


def test_the_step_policy_recovers_from_a_non_convergence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One evaluation fails after it has stepped both FMUs (as an FMU refusing a wild iterate
    would): the master must roll both back and halve; an FMU refuses a doStep whose time is not
    its own, so a missing rollback cannot go unnoticed."""
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="python")[0]
    ref = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    real = newton.NewtonMaster.evaluate
    failed: list[float] = []

    def flaky(self, t, H, u, y0, ref0, ref1, rollback):  # noqa: ANN001, ANN202
        out = real(self, t, H, u, y0, ref0, ref1, rollback)
        if t > 0.01 and not failed:
            failed.append(t)
            raise newton.FMICallException("fmi2DoStep", 3)
        return out

    monkeypatch.setattr(newton.NewtonMaster, "evaluate", flaky)
    sim = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    assert failed and sim.summary["counts"]["halvings"] == 1
    assert sim.rows[-1, 0] == pytest.approx(0.05, rel=1e-12)
    q_ref, q = ref.rows[-1, 5:7], sim.rows[-1, 5:7]
    assert np.max(np.abs(q - q_ref)) < 1e-4 * np.max(np.abs(ref.rows[:, 15]))


def test_the_accepted_state_is_that_of_the_converged_u(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    cp = pair.initialise(plan, "_acc")
    nm = newton.NewtonMaster(cp, plan.make_trajectory())
    try:
        y = nm.plant_outputs()
        u = np.array(nm.C.slave.getReal(nm.c_out))[:2]
        res = nm.macro_step(0.0, 20 * plan.h_lim, u, y)
        assert res is not None
        assert np.array_equal(np.array(nm.P.slave.getReal(nm.p_u)), res[0])
        assert np.array_equal(nm.plant_outputs(), res[2])
    finally:
        nm.free()
        cp.free()


def test_no_convergence_stops_with_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="python")[0]
    monkeypatch.setattr(newton.NewtonMaster, "macro_step", lambda self, *a, **k: None)
    with pytest.raises(errors.RunError, match="no convergence at t = 0"):
        simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)


# ------------------------------------------------------------- the C kernel against the reference

def both(plan: CasePlan) -> dict[str, case_run.Simulated | tuple[type, str]]:
    """The run with each loop: the Simulated, or (exception type, message)."""
    out: dict = {}
    for loop in ("c", "python"):
        plan.loop = loop
        try:
            out[loop] = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
        except Exception as exc:  # noqa: BLE001
            out[loop] = (type(exc), str(exc))
    return out


def assert_same(out: dict) -> None:
    c, py = out["c"], out["python"]
    assert isinstance(c, case_run.Simulated) and isinstance(py, case_run.Simulated), (c, py)
    assert c.rows.shape == py.rows.shape
    assert np.array_equal(c.rows, py.rows)
    assert c.summary["extrema"] == py.summary["extrema"]
    assert c.summary["counts"] == py.summary["counts"]
    assert (c.summary["loop"], py.summary["loop"]) == ("c", "python")


def test_the_c_kernel_equals_the_python_reference_bitwise(tmp_path: Path) -> None:
    for plan in plans(tmp_path, 0.05, [2.0, 10.0], ["zero", "caption"]):
        out = both(plan)
        assert_same(out)
        assert out["c"].summary["counts"]["macro_steps"] == out["c"].rows.shape[0] - 1


def test_the_c_kernel_equals_the_python_reference_with_halvings(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(newton, "MAX_ITER", 2)  # too few iterations for the long steps: they are halved
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    out = both(plan)
    assert_same(out)
    assert out["c"].summary["counts"]["halvings"] >= 5


def test_the_c_kernel_continues_across_row_buffers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="c")[0]
    ref = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    monkeypatch.setattr(newton, "ROWS_BLOCK", 3)
    monkeypatch.setattr(newton, "REF_CAP", 2)
    fills: list[int] = []
    real_evaluate = newton.Reference.evaluate
    monkeypatch.setattr(newton.Reference, "evaluate", lambda self, n: (fills.append(n), real_evaluate(self, n)))
    sim = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    assert np.array_equal(sim.rows, ref.rows) and sim.summary["counts"] == ref.summary["counts"]
    assert len(fills) >= sim.summary["counts"]["macro_steps"] // 2 and max(fills) == 2


def test_no_convergence_gives_the_same_clear_error_from_the_c_kernel(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(newton, "NEWTON_TOL", -1.0)  # never converged
    out = both(plans(tmp_path, 0.05, [2.0], ["caption"])[0])
    assert out["c"] == out["python"]
    exc_type, msg = out["c"]
    assert exc_type is errors.RunError
    assert msg.startswith("Newton master: no convergence at t = 0 s even with a macro step of ")
    assert msg.endswith(f"after {newton.MAX_HALVINGS} halvings")


DOSTEP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
GETSTATE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)


def test_an_fmu_error_in_the_c_kernel_is_a_non_convergence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The plant's fmi2DoStep reports an error once, after it has stepped (t > 0.01): both loops
    roll back and halve, with the same rows and counts."""
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    plan.loop = "c"
    ref = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    failed: list[tuple[str, float]] = []
    keep: list = []
    real_functions = newton_kernel.fmu_functions

    def functions(slave):  # noqa: ANN001, ANN202
        f = real_functions(slave)
        if slave.instance_name.startswith("plant"):
            real = DOSTEP(f.step)

            def step(c, t, h, flag):  # noqa: ANN001, ANN202
                st = real(c, t, h, flag)
                if t > 0.01 and not any(w == "c" for w, _ in failed):
                    failed.append(("c", t))
                    return 3
                return st
            keep.append(DOSTEP(step))
            f.step = ctypes.cast(keep[-1], ctypes.c_void_p).value
        return f

    monkeypatch.setattr(newton_kernel, "fmu_functions", functions)
    real_do_step = FMU2Slave.doStep

    def do_step(self, t, h, *a):  # noqa: ANN001, ANN202
        real_do_step(self, t, h, *a)
        if self.instanceName.startswith("plant") and t > 0.01 and not any(w == "python" for w, _ in failed):
            failed.append(("python", t))
            raise newton.FMICallException("fmi2DoStep", 3)

    monkeypatch.setattr(FMU2Slave, "doStep", do_step)
    out = both(plan)
    assert [w for w, _ in failed] == ["c", "python"] and failed[0][1] == failed[1][1]
    assert_same(out)
    sim = out["c"]
    assert sim.summary["counts"]["halvings"] == 1
    assert sim.rows[-1, 0] == pytest.approx(0.05, rel=1e-12)
    q_ref, q = ref.rows[-1, 5:7], sim.rows[-1, 5:7]
    assert np.max(np.abs(q - q_ref)) < 1e-4 * np.max(np.abs(ref.rows[:, 15]))


def test_a_failing_state_save_stops_the_c_kernel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="c")[0]
    keep: list = []
    calls = [0]
    real_functions = newton_kernel.fmu_functions

    def functions(slave):  # noqa: ANN001, ANN202
        f = real_functions(slave)
        if slave.instance_name.startswith("controller"):
            real = GETSTATE(f.get_state)

            def get_state(c, p):  # noqa: ANN001, ANN202
                calls[0] += 1
                return 3 if calls[0] == 5 else real(c, p)
            keep.append(GETSTATE(get_state))
            f.get_state = ctypes.cast(keep[-1], ctypes.c_void_p).value
        return f

    monkeypatch.setattr(newton_kernel, "fmu_functions", functions)
    with pytest.raises(errors.RunError, match=r"oya_controller\.fmu: fmi2GetFMUstate failed"):
        simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    assert calls[0] == 5


class _Failing:
    """A trajectory whose evaluate() fails beyond t = 0.01 (the kernel's callback must pass it on)."""

    def __init__(self, traj) -> None:  # noqa: ANN001
        self.traj = traj

    def evaluate(self, t):  # noqa: ANN001, ANN201
        if np.max(t) > 0.01:
            raise ValueError("trajectory failed")
        return self.traj.evaluate(t)

    def __call__(self, t: float):  # noqa: ANN204
        qd, qdd = self.evaluate(np.array([float(t)]))
        return qd[0], qdd[0]


def test_a_failing_reference_is_raised_from_both_loops(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    make = plan.make_trajectory
    plan.make_trajectory = lambda: _Failing(make())  # type: ignore[method-assign]
    out = both(plan)
    assert out["c"] == out["python"] == (ValueError, "trajectory failed")


def test_the_reference_table_is_the_trajectory_at_the_step_ends(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["zero"])[0]
    sim = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    qd, qdd = plan.make_trajectory().evaluate(sim.rows[:, 0])  # (a lookup off by one entry: ~1e-4)
    np.testing.assert_allclose(sim.rows[:, 1:3], qd, rtol=1e-13, atol=0)
    np.testing.assert_allclose(sim.rows[:, 3:5], qdd, rtol=1e-13, atol=1e-300)


def test_the_newton_kernel_builds_with_the_warnings_as_errors(tmp_path: Path) -> None:
    lib = kernel_build.build("newton", tmp_path / "libnewton.so")
    assert lib.is_file()
    assert not kernel_build.stale(lib, kernel_build.sources("newton"))


def test_recorded_rows_follow_the_explicit_masters_rule() -> None:
    """First and last kept; later rows at least min(max_dt, T/max_rows) apart; the short first
    steps (doubling from a tiny h) kept log-spaced; nothing kept closer than both rules allow."""
    H0, T, max_rows, max_dt, per_decade = 1e-6, 1.0, 1000, 1e-2, 10
    t = [0.0]
    h = H0
    while t[-1] < T:
        t.append(min(T, t[-1] + h))
        h = min(2 * h, 3e-4)
    t = np.array(t)
    k = observers.time_rule(t, T, max_rows, max_dt, per_decade)
    assert k[0] == 0 and k[-1] == t.size - 1 and np.all(np.diff(k) > 0)
    dt, grow = min(max_dt, T / max_rows), 10 ** (1 / per_decade)
    kept = t[k]
    gaps_ok = (np.diff(kept[:-1]) >= dt) | (kept[1:-1] >= grow * kept[:-2])
    assert np.all(gaps_ok)
    assert np.all(t[1:8] == kept[1:8])          # the doubling steps: each a factor 2 later
    assert T / (dt + 3e-4) <= k.size <= T / dt + 60  # about one row per dt (a step overshoots it)
    # every dropped row lies closer to the last kept one than both rules allow
    last = 0.0
    for i in range(1, t.size - 1):
        if i in set(k.tolist()):
            last = t[i]
        else:
            assert t[i] - last < dt and t[i] < grow * last


def test_the_csv_rows_are_a_subset_of_every_macro_step(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["zero"])[0]
    plan.max_rows, plan.max_dt, plan.log_per_decade = 5, 0.01, 1  # rows 10 ms or a factor 10 apart
    full = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim, record_every_step=True)
    rec = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    k = observers.time_rule(full.rows[:, 0], plan.T, plan.max_rows, plan.max_dt, plan.log_per_decade)
    assert np.array_equal(rec.rows, full.rows[k]) and rec.rows.shape[0] < full.rows.shape[0]
    assert rec.summary["extrema"] == full.summary["extrema"]  # over every step either way
    assert rec.summary["h"] == full.summary["h"]


def test_a_fixed_macro_step_from_the_first_step_on(tmp_path: Path) -> None:
    """step.h with the Newton coupling: every macro step is h (the last one may be shorter),
    with no growth from h_lim; the run still agrees with the growing policy's."""
    sc = load_scenario(None).with_overrides(T=0.05, betas=[2.0], cases=["zero"], coupling="newton")
    sc.data["step"]["h"] = 2.5e-3
    plan = planning.make_plans(sc, tmp_path, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER)[0]
    assert plan.options["fixed"] and plan.h == 2.5e-3 and "fixed macro step" in plan.step_note
    sim = case_run.simulate(plan, record_every_step=True)
    dt = np.diff(sim.rows[:, 0])
    assert sim.summary["counts"]["halvings"] == 0 and np.allclose(dt, 2.5e-3, rtol=1e-9, atol=0)
    grow = simulate(plan, h_first=plan.h_lim, h_max=2.5e-3, record_every_step=True)
    assert np.diff(grow.rows[:, 0])[0] < 1e-4  # the other policy starts at h_lim
    qt = lambda s: np.hypot(*(s.rows[-1, 5:7] - s.rows[-1, 1:3]))  # noqa: E731
    assert abs(qt(sim) - qt(grow)) <= 0.01 * np.max(sim.rows[:, 15])
