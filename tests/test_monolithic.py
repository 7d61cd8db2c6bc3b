"""The monolithic reference (harness/paper/monolithic.py) integrates s_hat in place of the observer's
s_e: check that this is the same ODE as the transcription's own, in its original coordinates."""
from __future__ import annotations

import casadi as ca
import numpy as np

from fmpy import read_model_description

from harness.paper import monolithic
from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT
from harness.system.trajectory import DEFAULT_EXPONENTIAL, from_spec
from fmu_src.model import rled as model


def _starts(path) -> dict[str, float]:  # noqa: ANN001
    """The FMU's parameters at their start values (the paper's true plant, nominal design)."""
    md = read_model_description(str(path), validate=False)
    return {v.name: float(v.start) for v in md.modelVariables
            if v.causality == "parameter" and v.type == "Real" and v.start is not None}


def _setup(q0_deg: list[float]):  # noqa: ANN202
    ref = from_spec(DEFAULT_EXPONENTIAL, None)
    q0 = np.radians(q0_deg)
    ctrl, p, z0 = monolithic.initial_state(_starts(DEFAULT_PLANT), {**_starts(DEFAULT_CONTROLLER), "beta": 10.0}, q0, ref)
    return ctrl, p, z0, ref


def test_the_s_hat_ode_is_the_s_e_ode_by_hand() -> None:
    """At random states: the plant part is the plant's rhs, Z' = s_hat and
    s_hat' = s_e' + ((gamma_e + 1)/beta + 1)(q_dot - q_d_dot), with s_e = s_hat - (c + 1) q_tilde."""
    ctrl, p, _, _ = _setup([65.0, -40.0])
    f = monolithic.closed_loop(ctrl, p, [0.3, -0.2])
    rhs = model.numeric_functions()["rled_rhs"]
    rng = np.random.default_rng(7)
    a = ctrl.c + 1.0
    for _ in range(20):
        z = rng.normal(size=10) * np.array([1, 1, 2, 2, 5, 5, 1e-2, 1e-2, 1e-3, 1e-3])
        q_d, q_d_dot = rng.normal(size=2), rng.normal(size=2)
        got = np.array(f(z, q_d, q_d_dot)).ravel()
        q, q_dot, I_P, s_hat, Z = z[0:2], z[2:4], z[4:6], z[6:8], z[8:10]
        s_e = s_hat - a * (q - q_d)
        c = np.concatenate([s_e, Z])
        u_P, s_hat_c = ctrl.output(c, q, I_P, q_d, q_d_dot)
        assert np.allclose(s_hat_c, s_hat, rtol=0, atol=1e-15 * a * np.max(np.abs(q - q_d)))  # round-off of (15)
        plant = np.array(rhs(z[:6], u_P, [0.3, -0.2], p)).ravel()
        c_dot = np.asarray(ctrl.derivative(c, q, q_d), dtype=float)
        want = np.concatenate([plant, c_dot[:2] + a * (q_dot - q_d_dot), c_dot[2:]])
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))


def test_a_solve_matches_one_in_the_original_coordinates() -> None:
    """50 ms from q_tilde(0) = [5, -5] deg at beta = 10 (the kilovolt transient): the solution in
    s_hat and one of the transcription's ODE in s_e agree to 1e-7 of the motion of q."""
    ctrl, p, z0, ref = _setup([65.0, -50.0])
    t = np.linspace(0.0, 0.05, 51)
    new = monolithic.cvodes(monolithic.closed_loop(ctrl, p, [0.0, 0.0]), z0, ref, t)
    rhs = model.numeric_functions()["rled_rhs"]
    z = ca.SX.sym("z", 10)
    ts = ca.SX.sym("t")
    q_d, q_d_dot = ref.symbolic(ts)
    u_P, _ = ctrl.output(z[6:], z[:2], z[4:6], q_d, q_d_dot)
    ode = ca.vertcat(rhs(z[:6], u_P, ca.DM([0.0, 0.0]), p), ctrl.derivative(z[6:], z[:2], q_d))
    F = ca.integrator("orig", "cvodes", {"x": z, "t": ts, "ode": ode}, 0.0, [float(s) for s in t[1:]],
                      {"reltol": 1e-8, "abstol": 1e-10, "max_num_steps": 10_000_000})
    z0_orig = z0.copy()
    z0_orig[6:8] = z0[6:8] - (ctrl.c + 1.0) * (z0[:2] - np.asarray(ref(0.0)[0]))
    old = np.column_stack([z0_orig, np.array(F(x0=z0_orig)["xf"])]).T
    motion = np.ptp(new[:, :2], axis=0)
    assert np.max(np.abs(new[:, :2] - old[:, :2]) / motion) < 1e-7
    assert np.max(np.abs(new[:, 4:6] - old[:, 4:6])) < 1e-6 * np.max(np.abs(old[:, 4:6]))
