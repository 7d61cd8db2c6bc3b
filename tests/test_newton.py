"""The strong-coupling (Newton) master: exact Hermite input, bitwise rollback, step policy, and
agreement with the monolithic solution at macro steps hundreds of times h_lim."""
from __future__ import annotations

import contextlib
import ctypes
import math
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
from harness.system import layout


def simulate(plan, h_first: float, h_max: float, record_every_step: bool = False) -> case_run.Simulated:  # noqa: ANN001
    """One Newton case with the given first and longest macro step (the scheme's step options)."""
    plan.coupling, plan.h = "newton", h_max
    plan.options = {**plan.options, "h_first": h_first}
    return case_run.simulate(plan, record_every_step=record_every_step)


def plans(tmp: Path, T: float, betas: list[float], cases: list[str], loop: str = "c",
          coupling: str | None = None) -> list[CasePlan]:
    sc = load_scenario(None)
    if coupling:
        sc.data["step"]["coupling"] = coupling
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
        # fewer plant steps than the explicit master at its default step, even over the first 0.6 s
        # (the electrical transient, where the error control keeps the macro steps short; over the
        # paper's 5 s the ratio is above 100: the bench)
        assert c["plant_steps"] * 5 < plan.n_steps, c


@contextlib.contextmanager
def at_start(plan: CasePlan, suffix: str):  # noqa: ANN201
    """A Newton master on a fresh pair at t = 0: (master, plant outputs, controller u_P, the FMU
    states saved there), freed afterwards."""
    cp = pair.initialise(plan, suffix)
    nm = newton.NewtonMaster(cp, plan.make_trajectory())
    keep = newton.FmuState(nm.P), newton.FmuState(nm.C)
    try:
        y = nm.plant_outputs()
        qd, qdd = nm.traj(0.0)
        nm.C.slave.setReal(nm.c_in, [*y[2:4], *y[4:6], *qd, *qdd])
        u = list(nm.C.slave.getReal(nm.c_out))[:2]
        for s in keep:
            s.save()
        yield nm, y, u, keep
    finally:
        for s in keep:
            s.free()
        nm.free()
        cp.free()


def test_a_rolled_back_macro_step_redone_is_bitwise_identical(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    with at_start(plan, "_rb") as (nm, y, u, keep):
        H = 20 * plan.h_lim
        jac = list(nm.jac)   # the master's own memory of the step: its Jacobians
        first = nm.macro_step(0.0, H, u, u, y)
        for s in keep:
            s.restore()
        nm.jac = list(jac)
        second = nm.macro_step(0.0, H, u, u, y)
        assert first is not None and second is not None
        for a, b in zip(first, second):
            assert np.array_equal(a, b)


def test_a_stale_jacobian_is_refreshed_and_the_step_converges_to_the_same_u(tmp_path: Path) -> None:
    """A macro step starting from a wrong Jacobian (the last converged one is only a guess) still
    converges, to the u of a start from finite differences within the Newton tolerance: the
    residual stalls, the Jacobian is refreshed."""
    plan = plans(tmp_path, 0.05, [10.0], ["caption"])[0]
    with at_start(plan, "_stale") as (nm, y, u, keep):
        H = 20 * plan.h_lim
        fresh = nm.macro_step(0.0, H, u, u, y)
        evaluations = nm.counts.plant_steps
        for s in keep:
            s.restore()
        nm.jac = [[[-5.0, 3.0], [2.0, 40.0]], None]   # nothing like I - dC/du
        stale = nm.macro_step(0.0, H, u, u, y)
        assert fresh is not None and stale is not None
        assert nm.counts.plant_steps - evaluations > 3   # it had to refresh (2 evaluations) after stalling
        scale = 1.0 + math.hypot(*fresh[0])
        assert math.hypot(stale[0][0] - fresh[0][0], stale[0][1] - fresh[0][1]) <= 10 * newton.NEWTON_TOL * scale


def test_the_step_policy_recovers_from_a_non_convergence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """One evaluation fails after it has stepped both FMUs (as an FMU refusing a wild iterate
    would): the master must roll both back and halve; an FMU refuses a doStep whose time is not
    its own, so a missing rollback cannot go unnoticed."""
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="python")[0]
    ref = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    real = newton.NewtonMaster.evaluate
    failed: list[float] = []

    def flaky(self, t, H, pu, pd, y0, ref0, ref1, rollback):  # noqa: ANN001, ANN202
        out = real(self, t, H, pu, pd, y0, ref0, ref1, rollback)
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
    """After a converged macro step the FMUs are at the end of the ramp to the converged u: the
    plant's input still reads the ramp's start u(t), its outputs are those of the last evaluation;
    a plant stepped from the same start over the same ramp by hand gives them bitwise."""
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    cp = pair.initialise(plan, "_acc")
    nm = newton.NewtonMaster(cp, plan.make_trajectory())
    keep = newton.FmuState(nm.P)
    try:
        keep.save()
        y = nm.plant_outputs()
        u = np.array(nm.C.slave.getReal(nm.c_out))[:2]
        H = 20 * plan.h_lim
        res = nm.macro_step(0.0, H, u, u, y)
        assert res is not None
        assert np.array_equal(np.array(nm.P.slave.getReal(nm.p_u)), u)
        assert np.array_equal(nm.plant_outputs(), res[2])
        keep.restore()
        nm.P.set_real(nm.p_u, list(u))
        nm.P.set_input_derivatives(nm.p_der_names, nm.p_der_order, newton.ramp(0.0, u, res[0], H, None))
        nm.P.do_step(0.0, H, False)
        assert np.array_equal(nm.plant_outputs(), res[2])
    finally:
        keep.free()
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
        c = out["c"].summary["counts"]
        assert c["macro_steps"] >= out["c"].rows.shape[0] - 1 and c["rejections"] > 0


def test_the_c_kernel_equals_the_python_reference_with_halvings(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(newton, "MAX_ITER", 2)  # too few iterations for the long steps: they are halved
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    plan.options = {"fixed": True}   # fixed macro steps of MULT h_lim (both(): h_first, h_max)
    out = both(plan)
    assert_same(out)
    assert out["c"].summary["counts"]["halvings"] >= 5


def test_the_c_kernel_continues_across_row_buffers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"], loop="c")[0]
    ref = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    monkeypatch.setattr(newton, "EXPONENTIAL_IN_C", False)   # the reference through the table
    monkeypatch.setattr(newton, "ROWS_BLOCK", 3)
    monkeypatch.setattr(newton, "REF_CAP", 2)
    fills: list[int] = []
    real_evaluate = newton.Reference.evaluate
    monkeypatch.setattr(newton.Reference, "evaluate", lambda self, n: (fills.append(n), real_evaluate(self, n)))
    sim = simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    assert np.array_equal(sim.rows, ref.rows) and sim.summary["counts"] == ref.summary["counts"]
    assert len(fills) >= sim.summary["counts"]["macro_steps"] and max(fills) == 1


def test_the_kernels_own_exponential_reference_is_the_callbacks_bitwise(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The C kernel computes the exponential reference itself (no callback) with the same
    values as Reference.evaluate through the table: the same rows and counts, bitwise."""
    plan = plans(tmp_path, 0.05, [10.0], ["caption"], coupling="newton")[0]   # error-controlled
    fills: list[int] = []
    real_evaluate = newton.Reference.evaluate
    monkeypatch.setattr(newton.Reference, "evaluate", lambda self, n: (fills.append(n), real_evaluate(self, n)))
    own = case_run.simulate(plan)
    assert fills == []
    monkeypatch.setattr(newton, "EXPONENTIAL_IN_C", False)
    through = case_run.simulate(plan)
    assert len(fills) >= through.summary["counts"]["macro_steps"] // 2   # an attempt: two macro steps
    assert own.rows.tobytes() == through.rows.tobytes() and own.summary["counts"] == through.summary["counts"]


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
    """A trajectory whose evaluate() and point() fail beyond t = 0.01 (the kernel's callback must pass it on)."""

    def __init__(self, traj) -> None:  # noqa: ANN001
        self.traj = traj

    def evaluate(self, t):  # noqa: ANN001, ANN201
        if np.max(t) > 0.01:
            raise ValueError("trajectory failed")
        return self.traj.evaluate(t)

    def point(self, t: float):  # noqa: ANN201 (what the Newton master's Reference calls)
        if t > 0.01:
            raise ValueError("trajectory failed")
        return self.traj.point(t)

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
    x = full.rows[:, [layout.COL[c] for c in observers.MOVING]]
    k = observers.time_rule(full.rows[:, 0], plan.T, plan.max_rows, plan.max_dt, plan.log_per_decade, x)
    assert np.array_equal(rec.rows, full.rows[k]) and rec.rows.shape[0] < full.rows.shape[0]
    # every kept row: by time, or an electrical signal moved by more than MOVE since the last kept one
    kept = full.rows[k]
    for j in range(1, len(k) - 1):
        by_time = kept[j, 0] - kept[j - 1, 0] >= plan.T / plan.max_rows or kept[j, 0] >= 10 * kept[j - 1, 0]
        a, b = x[k[j]], x[k[j - 1]]
        assert by_time or np.any(np.abs(a - b) > observers.MOVE * np.maximum(np.abs(a), np.abs(b)))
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


# ------------------------------------------------------------------ error control (embedded estimate)

def controlled(plan: CasePlan, h_first: float | None = None, **run_options) -> case_run.Simulated:  # noqa: ANN003
    """One Newton case with the default error control (h_first: the first attempt's step)."""
    plan.coupling = "newton"
    if h_first is not None:
        plan.options = {**plan.options, "h_first": h_first}
    return case_run.simulate(plan, record_every_step=True, **run_options)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_a_step_with_a_large_error_estimate_is_rejected_and_redone_smaller(tmp_path: Path, loop: str) -> None:
    """The first attempt's error estimate forced to infinity: it is rejected, both FMUs are
    rolled back to t = 0 and the step is redone FAC_MIN times shorter; what follows is bitwise
    what a fresh run does from the initial state with that first step, except that the step
    controller does not let the step grow right after a rejection: the same first accepted
    macro step."""
    def new_plan() -> CasePlan:
        return plans(tmp_path, 0.002, [2.0], ["zero"], loop=loop, coupling="newton")[0]

    base = controlled(new_plan())
    h0 = new_plan().options["h_first"]
    forced = controlled(new_plan(), force_reject=0)
    H = newton.FAC_MIN * h0
    assert forced.summary["counts"]["rejections"] >= 1
    assert forced.rows[1, 0] == H                  # redone and accepted
    assert base.rows[1, 0] > H                     # unforced, the first step is longer
    fresh = controlled(new_plan(), h_first=H)
    assert np.array_equal(forced.rows[:2], fresh.rows[:2])


def test_a_forced_rejection_later_in_the_run_is_the_same_in_both_loops(tmp_path: Path) -> None:
    out = {}
    for loop in ("c", "python"):
        plan = plans(tmp_path, 0.003, [10.0], ["caption"], loop=loop, coupling="newton")[0]
        out[loop] = controlled(plan, force_reject=40)
        base = controlled(plans(tmp_path, 0.003, [10.0], ["caption"], loop=loop, coupling="newton")[0])
        assert not np.array_equal(out[loop].rows[-1], base.rows[-1])  # the rejection changed the run
    assert_same(out)


def test_the_rollback_of_an_attempt_restores_both_fmus_bitwise(tmp_path: Path) -> None:
    """attempt, restore_attempt, attempt again with a shorter step: the same results as that
    shorter attempt from the initial state of a fresh pair (and the FMUs' outputs after it)."""
    def start(plan: CasePlan, suffix: str):  # noqa: ANN202
        cp = pair.initialise(plan, suffix)
        nm = newton.NewtonMaster(cp, plan.make_trajectory())
        y = nm.plant_outputs()
        ref = nm.traj.point(0.0)
        nm.C.slave.setReal(nm.c_in, [*y[2:4], *y[4:6], *ref])
        out = list(nm.C.slave.getReal(nm.c_out))
        return cp, nm, y, out, ref

    plan = plans(tmp_path, 0.05, [10.0], ["caption"])[0]
    tol = newton.Tolerance.of(newton.RTOL, newton.ATOL)
    H = 200 * plan.h_lim
    cp, nm, y, out, ref = start(plan, "_a")
    cp2, nm2, y2, out2, ref2 = start(plan, "_b")
    try:
        M = newton.magnitudes(y, out, ref)
        first = nm.attempt(0.0, H, out[:2], y, M, ref, tol)
        assert first is not None and first[0] > 1.0    # 200 h_lim at beta = 10: far above the tolerance
        nm.restore_attempt()
        nm.forget_attempt()   # the rejection's rollback of the master: its Jacobians as before the attempt
        redo = nm.attempt(0.0, H / 8, out[:2], y, M, ref, tol)
        again = nm2.attempt(0.0, H / 8, out2[:2], y2, newton.magnitudes(y2, out2, ref2), ref2, tol)
        assert redo is not None and redo == again
        assert nm.plant_outputs() == nm2.plant_outputs()
        assert list(nm.C.slave.getReal(nm.c_out)) == list(nm2.C.slave.getReal(nm2.c_out))
    finally:
        for m, c in ((nm, cp), (nm2, cp2)):
            m.free()
            c.free()


def _second_order_run(rtol: float, T: float = 4.0):  # noqa: ANN202
    """y' = -2 (y - cos 3t) - 3 sin 3t, y(0) = 2: y = cos 3t + e^(-2t), advanced by the midpoint
    rule (second order, as the ramp coupling) with the difference to the Bogacki-Shampine
    third-order solution of the same step as its error estimate (O(H^3), as the companion's)
    and newton.StepControl (the controller of the Python loop, which the kernel's control()
    mirrors). Returns (t, y, worst error relative to rtol (1 + |y|), steps, rejections, H)."""
    def f(t: float, y: float) -> float:
        return -2.0 * (y - math.cos(3 * t)) - 3.0 * math.sin(3 * t)

    ctl = newton.StepControl(h_max=0.5)
    t, y, H = 0.0, 2.0, 1e-4
    ts, ys, hs, rejections = [t], [y], [], 0
    while t < T * (1 - 1e-14):
        Hs = min(H, T - t)
        k1 = f(t, y)
        k2 = f(t + Hs / 2, y + Hs / 2 * k1)
        k3 = f(t + 3 * Hs / 4, y + 3 * Hs / 4 * k2)
        y2 = y + Hs * k2
        y3 = y + Hs * (2 * k1 + 3 * k2 + 4 * k3) / 9
        err = abs(y2 - y3) / (rtol * max(abs(y2), abs(y)) + rtol * 1e-3)
        ok, H = ctl.propose(Hs, err)
        if not ok:
            rejections += 1
            continue
        t, y = t + Hs, y2
        ts.append(t)
        ys.append(y)
        hs.append(Hs)
    ts, ys = np.array(ts), np.array(ys)
    exact = np.cos(3 * ts) + np.exp(-2 * ts)
    return ts, ys, float(np.max(np.abs(ys - exact) / (1 + np.abs(exact)))), len(hs), rejections, np.array(hs)


def test_the_step_controller_on_a_second_order_scheme() -> None:
    """With a second-order scheme and an O(H^3) estimate the controller's law H err^(-1/3) holds
    the local error at rtol per step: H ~ rtol^(1/3) and the global error O(H^2) ~ rtol^(2/3)
    (4.6x per decade; measured here: above 3.5x), the number of steps 10^(1/3) times per decade."""
    res = {r: _second_order_run(r) for r in (1e-2, 1e-3, 1e-4, 1e-5)}
    errs = [res[r][2] for r in sorted(res, reverse=True)]
    steps = [res[r][3] for r in sorted(res, reverse=True)]
    for a, b in zip(errs, errs[1:]):
        assert a > 3.5 * b, errs
    for a, b in zip(steps, steps[1:]):
        assert 1.6 < b / a < 2.8, steps       # 10^(1/3) = 2.15 per decade
    for rtol, (t, y, err, n, rej, hs) in res.items():
        assert err <= 3.0 * rtol ** (2.0 / 3.0), (rtol, err)
    # a rejected step is followed by no growth, a rejection shrinks by at least FAC_MIN
    ctl = newton.StepControl(h_max=1.0)
    assert ctl.propose(1.0, 8.0) == (False, pytest.approx(newton.SAFETY / 2.0))   # 8^(1/3) = 2
    assert ctl.propose(0.45, 1e-6) == (True, 0.45)
    assert ctl.propose(0.45, 1e-6) == (True, 0.45 * newton.FAC_MAX)
    assert ctl.propose(0.9, math.inf) == (False, 0.9 * newton.FAC_MIN)
    assert ctl.propose(0.18, math.nan) == (False, 0.18 * newton.FAC_MIN)


def _stiff_limit_amplification(omega: float, damping: float, n: int = 60) -> float:
    """The current loop's stiff mode under the plant's ramp (newton.ramp) in the limit of an
    infinitely fast loop (L I' = u, u = -G I, G H / L -> oo: each step's integral of u is zero):
    steps of constant ratio omega from a disturbance, the geometric mean of |u_{k+1} / u_k|."""
    real = newton.DAMPING
    newton.DAMPING = damping
    try:
        H, t, u_p, u_t, hp = 1.0, 0.0, 0.0, 1.0, 1.0 / omega

        def mean(u1: float) -> float:
            d = newton.ramp(t, (u_t, 0.0), (u1, 0.0), H, (t - hp, (u_p, 0.0)))
            return u_t + d[0] * H / 2.0 + d[2] * H * H / 6.0

        start = abs(u_t)
        for _ in range(n):
            a, b = mean(0.0), mean(1.0)
            u1 = -a / (b - a)          # the step's integral of u vanishes
            u_p, u_t, hp = u_t, u1, H   # time from the step's start: t stays 0
            H *= omega
        return (abs(u_t) / start) ** (1.0 / n)
    finally:
        newton.DAMPING = real


def test_the_bent_ramp_damps_the_current_loops_stiff_mode() -> None:
    """The plain ramp is the trapezoidal rule for the current loop: its stiff mode comes out of
    every step multiplied by -1. The bend damps it for every step ratio the controller makes
    (FAC_MIN after a rejection to FAC_MAX), and the ramp still reaches u(t + H)."""
    for omega in (newton.FAC_MIN, 0.5, 1.0, newton.FAC_MAX):
        assert _stiff_limit_amplification(omega, 0.0) == pytest.approx(1.0, abs=1e-9)
        assert _stiff_limit_amplification(omega, newton.DAMPING) < 0.75, omega
    d = newton.ramp(0.2, (3.0, -1.0), (3.5, -2.0), 0.1, (0.15, (2.0, 0.5)))
    for i, (u_t, u1) in enumerate(((3.0, 3.5), (-1.0, -2.0))):
        assert u_t + d[i] * 0.1 + d[2 + i] * 0.1 ** 2 / 2.0 == pytest.approx(u1, rel=1e-14)


def test_a_csv_trajectory_runs_in_both_loops_bitwise(tmp_path: Path) -> None:
    """A reference from a CSV file has no closed form: the kernel asks for it through the callback
    (before, the base class's closed_form() failed on the missing exponential's parameters)."""
    csv = tmp_path / "traj.csv"
    lines = ["t,q_d[1],q_d[2],q_d_dot[1],q_d_dot[2]"]
    for k in range(41):
        t = 0.05 * k
        s, ds = math.sin(math.pi * t / 2.0) ** 2, math.pi / 2.0 * math.sin(math.pi * t)
        lines.append(f"{t!r},{60 + 25 * s!r},{-45 - 30 * s!r},{25 * ds!r},{-30 * ds!r}")
    csv.write_text("\n".join(lines) + "\n")
    out = {}
    for loop in ("c", "python"):
        sc = load_scenario(None)
        sc.data["step"]["coupling"] = "newton"
        sc.data["T"], sc.data["betas"] = 0.05, [4.0]
        sc.data["cases"] = [c for c in sc.data["cases"] if c["name"] == "zero"]
        sc.data["trajectory"] = {"type": "csv", "path": str(csv), "units": "deg"}
        plan = planning.make_plans(sc, tmp_path / loop, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER, loop=loop)[0]
        assert plan.make_trajectory().closed_form() is None
        out[loop] = case_run.simulate(plan)
    assert_same(out)


def test_a_restart_after_rejections_is_the_same_in_both_loops(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """RESTART_AFTER rejections in a row (here one, forced): the next attempt holds u(t + H) over a
    step of at most RESTART_H h_lim and is accepted without the error test; both loops alike."""
    monkeypatch.setattr(newton, "RESTART_AFTER", 1)
    out = {}
    for loop in ("c", "python"):
        plan = plans(tmp_path, 0.003, [10.0], ["caption"], loop=loop, coupling="newton")[0]
        out[loop] = controlled(plan, force_reject=30)
        c = out[loop].summary["counts"]
        assert c["restarts"] >= 1 and c["rejections"] >= 1
    assert_same(out)
    t = out["c"].rows[:, 0]
    assert np.min(np.diff(t)) <= newton.RESTART_H * plans(tmp_path, 0.003, [10.0], ["caption"])[0].h_lim * (1 + 1e-12)
