"""An independent monolithic solution of the closed loop, to check the co-simulation against.

One ODE: the symbolic plant (rled/model.py through CasADi, not the FMU's C) and the
continuous-time controller of harness/oya_reference.py (a separate Python transcription of (15),
(29), (30) in the observer's original coordinates, not the C), with state
z = [q, q_dot, I_P, s_e, Z]. No sampling and no zero-order hold: what differs from the
co-simulation is the coupling.

Solver: CVODES (BDF, Newton with the exact Jacobian from CasADi's algorithmic differentiation,
rtol 1e-8) when the reference trajectory has a symbolic form (the default exponential one);
scipy's Radau otherwise (a CSV trajectory), with the same tolerances but slower. Both are stiff,
implicit, error-controlled solvers: the current loop's pole at about -(gamma_I + R)/L (up to
-2.6e6 /s at beta = 10) costs them nothing once its transient is over.
"""
from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from harness.oya_reference import OyaReference
from rled import model

Reference = Callable[[float], tuple[np.ndarray, np.ndarray]]  # t -> (q_d, q_d_dot)

# Tighter is not better here: in the observer's original coordinates s_hat is a difference of
# numbers about (gamma_e + 1)/beta times larger, and below about 1e-9 CVODES's local error tests
# are fed round-off (tens of thousands of step rejections per 0.05 s). At 1e-8 the solution agrees
# with one at 1e-7 to 1e-8 deg in q_tilde at beta = 10 (measured), far inside the 1 % criterion.
RTOL = 1e-8
ATOL = 1e-10


def _setup(plant: dict[str, float], controller: dict[str, float], q0: np.ndarray, ref: Reference):
    """The controller transcription set up as the harness sets up the FMU: u_bar from the
    holding voltage, latched at rest at q0. Returns (ctrl, plant p vector, z0)."""
    fns = model.numeric_functions()
    p = model.param_vector(plant)
    I0 = np.array(fns["rled_hold"](q0, p)[0]).ravel()
    u_hold = np.array([plant["R[1]"], plant["R[2]"]]) * I0
    ctrl = OyaReference({**controller, "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
    qd0, _ = ref(0.0)
    c0 = np.asarray(ctrl.initial_state(q0, np.asarray(qd0), I0), dtype=float)
    z0 = np.concatenate([q0, np.zeros(model.N_Q), I0, c0])
    return ctrl, p, z0


def _split(z):  # noqa: ANN001, ANN202
    nx = model.N_X
    return z[:nx], z[nx:], z[:2], z[4:6]


def _cvodes(ctrl: OyaReference, p: list[float], z0: np.ndarray, ref, t_eval: np.ndarray,  # noqa: ANN001
            tau: list[float]) -> np.ndarray:
    rhs = model.numeric_functions()["rled_rhs"]
    z = ca.SX.sym("z", z0.size)
    t = ca.SX.sym("t")
    x, c, q, I_P = _split(z)
    q_d, q_d_dot = ref.symbolic(t)
    u_P, _ = ctrl.output(c, q, I_P, q_d, q_d_dot)
    ode = ca.vertcat(rhs(x, u_P, ca.DM(tau), p), ctrl.derivative(c, q, q_d))
    F = ca.integrator("closed_loop", "cvodes", {"x": z, "t": t, "ode": ode}, float(t_eval[0]),
                      [float(s) for s in t_eval[1:]],
                      {"reltol": RTOL, "abstol": ATOL, "max_num_steps": 10_000_000})
    out = np.array(F(x0=z0)["xf"])
    return np.column_stack([z0, out]).T


def _radau(ctrl: OyaReference, p: list[float], z0: np.ndarray, ref: Reference, t_eval: np.ndarray,
           tau: list[float]) -> np.ndarray:
    rhs = model.numeric_functions()["rled_rhs"]
    tau_dist = np.asarray(tau, dtype=float)

    def f(t: float, z: np.ndarray) -> np.ndarray:
        x, c, q, I_P = _split(z)
        q_d, q_d_dot = ref(t)
        u_P, _ = ctrl.output(c, q, I_P, q_d, q_d_dot)
        xdot = np.array(rhs(x, u_P, tau_dist, p)).ravel()
        return np.concatenate([xdot, np.asarray(ctrl.derivative(c, q, q_d), dtype=float)])

    sol = solve_ivp(f, (float(t_eval[0]), float(t_eval[-1])), z0, method="Radau", t_eval=t_eval,
                    rtol=RTOL, atol=ATOL)
    if not sol.success:
        raise RuntimeError(f"monolithic solve failed: {sol.message}")
    return sol.y.T


def simulate(plant: dict[str, float], controller: dict[str, float], q0: np.ndarray, ref: Reference,
             t_eval: np.ndarray, tau_dist: tuple[float, float] = (0.0, 0.0)) -> dict[str, np.ndarray]:
    """Closed loop from rest at q0 (held by u_hold) over t_eval[0] = 0 .. t_eval[-1], with the
    constant disturbance torque tau_dist (Remark 3)."""
    q0 = np.asarray(q0, dtype=float)
    t_eval = np.asarray(t_eval, dtype=float)
    ctrl, p, z0 = _setup(plant, controller, q0, ref)
    solve = _cvodes if hasattr(ref, "symbolic") else _radau
    Z = solve(ctrl, p, z0, ref, t_eval, [float(v) for v in tau_dist])
    q_d = np.asarray(ref.evaluate(t_eval)[0]) if hasattr(ref, "evaluate") else np.array([ref(s)[0] for s in t_eval])
    return {"t": t_eval, "q": Z[:, :2], "q_tilde": Z[:, :2] - q_d, "q_dot": Z[:, 2:4], "I_P": Z[:, 4:6]}


def simulate_case(case, t_eval: np.ndarray) -> dict[str, np.ndarray]:  # noqa: ANN001 (results.Case)
    """The monolithic solution of one recorded co-simulation case, at the given times."""
    return simulate({k: float(v) for k, v in case.plant_parameters.items()},
                    {k: float(v) for k, v in case.controller_parameters.items()},
                    np.asarray(case.q0, dtype=float), case.reference(), np.asarray(t_eval, dtype=float),
                    case.extra.get("tau_dist", [0.0, 0.0]))
