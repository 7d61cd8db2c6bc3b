"""An independent monolithic solution of the closed loop, to check the co-simulation against.

One ODE: the symbolic plant (fmu_src/model/rled.py through CasADi, not the FMU's C) and the
continuous-time controller of harness/paper/oya_reference.py (a separate Python transcription of (15),
(29), (30) in the observer's original coordinates, not the C), with state
z = [q, q_dot, I_P, s_e, Z]. No sampling and no zero-order hold: what differs from the
co-simulation is the coupling.

Integration variables: z = [q, q_dot, I_P, s_hat, Z], the observer's s_hat in place of its s_e.
The map is the transcription's own (15), s_hat = s_e + (terms in q_tilde), and d/dt s_hat is its
chain rule (CasADi's jtimes) through s_e' of the transcription and q_dot, q_d_dot: the same ODE,
but well conditioned. In s_e, s_hat is a difference of numbers about (gamma_e + 1)/beta (up to
3e3) times larger, and CVODES's local error tests were fed round-off (0.2 s to 14 s a case,
erratic with the tolerance); in s_hat the same cases take 0.04-0.4 s. (The controller FMU
integrates a third set, w = s_hat - q_tilde, with no q_dot: it has none.)

Solver: CVODES (BDF, Newton with the exact Jacobian from CasADi's algorithmic differentiation)
when the reference trajectory has a symbolic form (the default exponential one); scipy's Radau
otherwise (a CSV trajectory), with the same tolerances but slower. Both are stiff, implicit,
error-controlled solvers: the current loop's pole at about -(gamma_I + R)/L (up to -2.6e6 /s at
beta = 10) costs them nothing once its transient is over.
"""
from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

from harness.paper.oya_reference import OyaReference
from fmu_src.model import rled as model

Reference = Callable[[float], tuple[np.ndarray, np.ndarray]]  # t -> (q_d, q_d_dot)

# Self-convergence against rtol 1e-11, atol 1e-13 (measured on the paper's cases): max ||q_tilde||
# error relative to its max 9e-5 for q_tilde(0) = 0 at beta = 10, 7e-6 at beta = 2, 1e-8 for
# q_tilde(0) = 5 deg; u_P, I_P within 3e-5 of their largest |value| in every decade window: far
# inside the checks' 1 % and 5 %. Tighter costs more than the accuracy is worth: atol 1e-11 gave
# the same errors (2.8e-5 at the zero case) but took 8x the steps on q_tilde(0) = [5, -5] deg at
# beta = 10 (82,000, in 1 to 10 ms: local error tests on components near zero, at the round-off
# of their computation); rtol 1e-11 there takes 17 million steps.
RTOL = 1e-9
ATOL = 1e-9


def warm() -> None:
    """Build what every solve shares (the plant model's numeric CasADi functions, once per
    process): before a fork, the workers inherit them."""
    model.numeric_functions()


def initial_state(plant: dict[str, float], controller: dict[str, float], q0: np.ndarray, ref: Reference):
    """The controller transcription set up as the harness sets up the FMU: u_bar from the
    holding voltage, latched at rest at q0. Returns (ctrl, plant p vector, z0)."""
    fns = model.numeric_functions()
    p = model.param_vector(plant)
    I0 = np.array(fns["rled_hold"](q0, p)[0]).ravel()
    u_hold = np.array([plant["R[1]"], plant["R[2]"]]) * I0
    ctrl = OyaReference({**controller, "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
    qd0, _ = ref(0.0)
    c0 = np.asarray(ctrl.initial_state(q0, np.asarray(qd0), I0), dtype=float)
    s_hat0 = np.asarray(ctrl.s_hat(c0, q0, np.asarray(qd0)), dtype=float)
    z0 = np.concatenate([q0, np.zeros(model.N_Q), I0, s_hat0, c0[model.N_Q:]])
    return ctrl, p, z0


def control_output(ctrl: OyaReference) -> ca.Function:
    """u_P(z, q_d, q_d_dot): the controller's output (30) on a state z = [q, q_dot, I_P, s_hat, Z]
    of the closed loop (s_e from s_hat by (15), as closed_loop does)."""
    n = model.N_Q
    z, q_d, q_d_dot = ca.SX.sym("z", model.N_X + 2 * n), ca.SX.sym("q_d", n), ca.SX.sym("q_d_dot", n)
    q, I_P = z[:n], z[2 * n:3 * n]
    zeta, Z = z[model.N_X:model.N_X + n], z[model.N_X + n:]
    s_e = zeta - ctrl.s_hat(ca.vertcat(ca.DM.zeros(n), Z), q, q_d)
    u_P, _ = ctrl.output(ca.vertcat(s_e, Z), q, I_P, q_d, q_d_dot)
    return ca.Function("u_P", [z, q_d, q_d_dot], [u_P])


def closed_loop(ctrl: OyaReference, p: list[float], tau: list[float]) -> ca.Function:
    """z' = f(z, q_d, q_d_dot) of the closed loop in z = [q, q_dot, I_P, s_hat, Z]."""
    n = model.N_Q
    z, q_d, q_d_dot = ca.SX.sym("z", model.N_X + 2 * n), ca.SX.sym("q_d", n), ca.SX.sym("q_d_dot", n)
    x, q, q_dot, I_P = z[:model.N_X], z[:n], z[n:2 * n], z[2 * n:3 * n]
    zeta, Z = z[model.N_X:model.N_X + n], z[model.N_X + n:]
    # s_e from s_hat: (15) is s_hat = s_e + (terms in q_tilde), so s_e = s_hat - (15) at s_e = 0
    s_e = zeta - ctrl.s_hat(ca.vertcat(ca.DM.zeros(n), Z), q, q_d)
    c = ca.vertcat(s_e, Z)
    u_P, _ = ctrl.output(c, q, I_P, q_d, q_d_dot)
    c_dot = ctrl.derivative(c, q, q_d)
    # d/dt s_hat: the chain rule of (15) through s_e', q_dot and q_d_dot
    se_, q_, qd_ = ca.SX.sym("se", n), ca.SX.sym("q", n), ca.SX.sym("qd", n)
    S = ctrl.s_hat(ca.vertcat(se_, Z), q_, qd_)
    dS = ca.jtimes(S, ca.vertcat(se_, q_, qd_), ca.vertcat(c_dot[:n], q_dot, q_d_dot))
    zeta_dot = ca.substitute(dS, ca.vertcat(se_, q_, qd_), ca.vertcat(s_e, q, q_d))
    ode = ca.vertcat(model.numeric_functions()["rled_rhs"](x, u_P, ca.DM(tau), p), zeta_dot, c_dot[n:])
    return ca.Function("closed_loop", [z, q_d, q_d_dot], [ode])


def cvodes(f: ca.Function, z0: np.ndarray, ref, t_eval: np.ndarray) -> np.ndarray:  # noqa: ANN001
    z = ca.SX.sym("z", z0.size)
    t = ca.SX.sym("t")
    q_d, q_d_dot = ref.symbolic(t)
    F = ca.integrator("closed_loop", "cvodes", {"x": z, "t": t, "ode": f(z, q_d, q_d_dot)}, float(t_eval[0]),
                      [float(s) for s in t_eval[1:]],
                      {"reltol": RTOL, "abstol": ATOL, "max_num_steps": 10_000_000})
    out = np.array(F(x0=z0)["xf"])
    return np.column_stack([z0, out]).T


def radau(f: ca.Function, z0: np.ndarray, ref: Reference, t_eval: np.ndarray) -> np.ndarray:
    from scipy.integrate import solve_ivp   # here: scipy.integrate alone takes 0.3 s to import

    def rhs(t: float, z: np.ndarray) -> np.ndarray:
        q_d, q_d_dot = ref(t)
        return np.array(f(z, q_d, q_d_dot)).ravel()

    sol = solve_ivp(rhs, (float(t_eval[0]), float(t_eval[-1])), z0, method="Radau", t_eval=t_eval,
                    rtol=RTOL, atol=ATOL)
    if not sol.success:
        raise RuntimeError(f"monolithic solve failed: {sol.message}")
    return sol.y.T


def simulate(plant: dict[str, float], controller: dict[str, float], q0: np.ndarray, ref: Reference,
             t_eval: np.ndarray, tau_dist: tuple[float, float] = (0.0, 0.0)) -> dict[str, np.ndarray]:
    """Closed loop from rest at q0 (held by u_hold) over t_eval[0] = 0 .. t_eval[-1], with the
    constant disturbance torque tau_dist (Remark 3): q, q_tilde, q_dot, I_P and the controller's
    u_P (30) at t_eval."""
    q0 = np.asarray(q0, dtype=float)
    t_eval = np.asarray(t_eval, dtype=float)
    ctrl, p, z0 = initial_state(plant, controller, q0, ref)
    f = closed_loop(ctrl, p, [float(v) for v in tau_dist])
    Z = cvodes(f, z0, ref, t_eval) if hasattr(ref, "symbolic") else radau(f, z0, ref, t_eval)
    if hasattr(ref, "evaluate"):
        q_d, q_d_dot = (np.asarray(a) for a in ref.evaluate(t_eval))
    else:
        q_d = np.array([ref(s)[0] for s in t_eval])
        q_d_dot = np.array([ref(s)[1] for s in t_eval])
    u_P = np.array(control_output(ctrl).map(t_eval.size)(Z.T, q_d.T, q_d_dot.T)).T
    return {"t": t_eval, "q": Z[:, :2], "q_tilde": Z[:, :2] - q_d, "q_dot": Z[:, 2:4], "I_P": Z[:, 4:6],
            "u_P": u_P}


def simulate_case(case, t_eval: np.ndarray) -> dict[str, np.ndarray]:  # noqa: ANN001 (results.Case)
    """The monolithic solution of one recorded co-simulation case, at the given times."""
    return simulate({k: float(v) for k, v in case.plant_parameters.items()},
                    {k: float(v) for k, v in case.controller_parameters.items()},
                    np.asarray(case.q0, dtype=float), case.reference(), np.asarray(t_eval, dtype=float),
                    case.extra.get("tau_dist", [0.0, 0.0]))
