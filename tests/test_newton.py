"""The strong-coupling (Newton) master: exact Hermite input, bitwise rollback, step policy, and
agreement with the monolithic solution at macro steps hundreds of times h_lim."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harness import master, monolithic, newton
from harness.scenario import load_scenario

MULT = 300.0  # macro step / h_lim


def plans(tmp: Path, T: float, betas: list[float], cases: list[str]) -> list[master.CasePlan]:
    sc = load_scenario(None)
    sc.data["T"] = T
    sc.data["betas"] = betas
    sc.data["cases"] = [c for c in sc.data["cases"] if c["name"] in cases]
    return master.make_plans(sc, tmp, master.DEFAULT_PLANT, master.DEFAULT_CONTROLLER)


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
        sim = newton.simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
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
    cp = master.initialise(plan, "_rb")
    nm = newton.NewtonMaster(cp, plan.make_trajectory())
    try:
        y = nm.plant_outputs()
        qd, qdd = nm.traj(0.0)
        nm.C.slave.setReal(nm.c_in, [*y[2:4], *y[4:6], *qd, *qdd])
        u = np.array(nm.C.slave.getReal(nm.c_out))[:2]
        H = 20 * plan.h_lim
        keep = newton._State(nm.P), newton._State(nm.C)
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
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    ref = newton.simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    real = newton.NewtonMaster.evaluate
    failed: list[float] = []

    def flaky(self, t, H, u, y0, ref0, ref1, rollback):  # noqa: ANN001, ANN202
        out = real(self, t, H, u, y0, ref0, ref1, rollback)
        if t > 0.01 and not failed:
            failed.append(t)
            raise newton.FMICallException("fmi2DoStep", 3)
        return out

    monkeypatch.setattr(newton.NewtonMaster, "evaluate", flaky)
    sim = newton.simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
    assert failed and sim.summary["counts"]["halvings"] == 1
    assert sim.rows[-1, 0] == pytest.approx(0.05, rel=1e-12)
    q_ref, q = ref.rows[-1, 5:7], sim.rows[-1, 5:7]
    assert np.max(np.abs(q - q_ref)) < 1e-4 * np.max(np.abs(ref.rows[:, 15]))


def test_the_accepted_state_is_that_of_the_converged_u(tmp_path: Path) -> None:
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    cp = master.initialise(plan, "_acc")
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
    plan = plans(tmp_path, 0.05, [2.0], ["caption"])[0]
    monkeypatch.setattr(newton.NewtonMaster, "macro_step", lambda self, t, H, u, y: None)
    with pytest.raises(master.RunError, match="no convergence at t = 0"):
        newton.simulate(plan, h_first=plan.h_lim, h_max=MULT * plan.h_lim)
