"""A strong-coupling master: implicit-Euler coupling solved by Newton with rollback.

The explicit (Gauss-Seidel) master must keep h below h_lim because the controller's -gamma_I I
feedback crosses the interface. This master takes macro steps hundreds of times longer, with
only what FMI 2.0 co-simulation offers (fmi2GetFMUstate / fmi2SetFMUstate, input derivatives):

Per macro step [t, t + H], with both FMUs' states saved at t:
  r(u) = u - C(u): hold u on the plant over the step; step the plant; give the controller q(t)
  over the step as the cubic Hermite curve through q, q_dot at both ends (and q_d likewise from
  the reference), as input derivatives of orders 1-3 at t; step the controller; set its inputs
  to the plant's outputs and the reference at t + H and read u_P there (feedthrough): that is
  C(u). Solve r(u) = 0 by Newton, the 2x2 Jacobian by finite differences through rollback
  (perturbation 1e-3 (1 + |u_j|)), refreshed every step, from the previous u; converged when
  |r| <= NEWTON_TOL (1 + |u|). Typically 3 evaluations for the Jacobian and one for the check.

Step policy: H starts at h_first and doubles after each accepted step up to h_max (and never
past T); a step whose Newton iteration does not converge in MAX_ITER iterations is rolled back
and halved, at most MAX_HALVINGS times in a row; then the run stops with a clear error.

What it models: the explicit master is a digital implementation sampled at 1/h; this one
approximates the continuous-time closed loop that Theorem 2 is about (the controller sees the
continuous q(t), reconstructed by the master from the plant's q and q_dot at the step ends; the
control law itself never uses q_dot). Extrema are taken at the macro-step ends; the peak of
||q_tilde|| also at 8 interior points of each step, on the cubics the controller saw.
"""
from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy.fmi1 import FMICallException

from harness import master
from harness.master import PLANT_OUT, RunError
from harness.results import COLUMNS

NEWTON_TOL = 1e-5
MAX_ITER = 8
MAX_HALVINGS = 12
FD_REL = 1e-3


@dataclass
class Counts:
    plant_steps: int = 0
    controller_steps: int = 0
    rollbacks: int = 0
    newton_iterations: int = 0
    macro_steps: int = 0
    halvings: int = 0


def hermite_derivatives(y0: np.ndarray, v0: np.ndarray, y1: np.ndarray, v1: np.ndarray,
                        H: float) -> np.ndarray:
    """Derivatives of orders 1-3 at the start of the cubic through (y0, v0) and (y1, v1) over H;
    shape (n, 3)."""
    a2 = (3.0 * (y1 - y0) / H - 2.0 * v0 - v1) / H
    a3 = (2.0 * (y0 - y1) / H + v0 + v1) / (H * H)
    return np.column_stack([v0, 2.0 * a2, 6.0 * a3])


class _State:
    """One reusable FMU-state buffer of an FMU (fmi2GetFMUstate overwrites it in place)."""

    def __init__(self, fmu) -> None:  # noqa: ANN001 (harness.fmu.Fmu)
        self.fmu = fmu
        self.ptr = ctypes.c_void_p()

    def save(self) -> None:
        s = self.fmu.slave
        if s.fmi2GetFMUstate(s.component, ctypes.byref(self.ptr)) != 0:
            raise RunError(f"{self.fmu.path.name}: fmi2GetFMUstate failed")

    def restore(self) -> None:
        s = self.fmu.slave
        if s.fmi2SetFMUstate(s.component, self.ptr) != 0:
            raise RunError(f"{self.fmu.path.name}: fmi2SetFMUstate failed")

    def free(self) -> None:
        s = self.fmu.slave
        if self.ptr.value:
            s.fmi2FreeFMUstate(s.component, ctypes.byref(self.ptr))


class NewtonMaster:
    def __init__(self, cp: master.Coupled, traj) -> None:  # noqa: ANN001
        self.P, self.C = cp.plant, cp.controller
        self.traj = traj
        self.counts = Counts()
        self.sP, self.sC = _State(self.P), _State(self.C)
        self.p_out = self.P.vrs(PLANT_OUT)            # q_dot, q, I_P
        self.p_u = self.P.vrs(["u_P[1]", "u_P[2]"])
        self.c_in = self.C.vrs(master.CTRL_IN)        # q, I_P, q_d, q_d_dot
        self.c_out = self.C.vrs(["u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]"])
        q1, q2 = self.C.vr["q[1]"], self.C.vr["q[2]"]
        d1, d2 = self.C.vr["q_d[1]"], self.C.vr["q_d[2]"]
        self.c_der_vr = [q1, q1, q1, q2, q2, q2, d1, d1, d1, d2, d2, d2]
        self.c_der_order = [1, 2, 3] * 4

    # -- one evaluation of C(u) over [t, t + H] from the saved states
    def plant_outputs(self) -> np.ndarray:
        return np.array(self.P.slave.getReal(self.p_out))

    def evaluate(self, t: float, H: float, u: np.ndarray, y0: np.ndarray, ref0, ref1, rollback: bool):  # noqa: ANN001
        if rollback:
            self.sP.restore()
            self.sC.restore()
            self.counts.rollbacks += 1
        self.P.slave.setReal(self.p_u, list(u))
        self.P.slave.doStep(t, H)
        self.counts.plant_steps += 1
        y1 = self.plant_outputs()
        qd0, qd_dot0 = ref0
        qd1, qd_dot1 = ref1
        dq = hermite_derivatives(y0[2:4], y0[0:2], y1[2:4], y1[0:2], H)
        dd = hermite_derivatives(qd0, qd_dot0, qd1, qd_dot1, H)
        self.C.slave.setRealInputDerivatives(self.c_der_vr, self.c_der_order,
                                             [*dq[0], *dq[1], *dd[0], *dd[1]])
        self.C.slave.doStep(t, H)
        self.counts.controller_steps += 1
        self.C.slave.setReal(self.c_in, [*y1[2:4], *y1[4:6], *qd1, *qd_dot1])
        out = np.array(self.C.slave.getReal(self.c_out))
        return out[:2], out, y1

    def macro_step(self, t: float, H: float, u: np.ndarray, y0: np.ndarray):  # noqa: ANN201
        """Newton on r(u) = u - C(u); returns (u, controller outputs, y(t+H)) or None."""
        ref0, ref1 = self.traj(t), self.traj(t + H)
        self.sP.save()
        self.sC.save()
        rollback = False
        for _ in range(MAX_ITER):
            self.counts.newton_iterations += 1
            try:  # an FMU refusing a wild iterate is a non-convergence: roll back and halve
                uc, out, y1 = self.evaluate(t, H, u, y0, ref0, ref1, rollback)
                rollback = True
                r = u - uc
                if not np.all(np.isfinite(r)):
                    break
                if np.linalg.norm(r) <= NEWTON_TOL * (1.0 + np.linalg.norm(u)):
                    return u, out, y1
                J = np.empty((2, 2))
                for j in range(2):
                    du = FD_REL * (1.0 + abs(u[j]))
                    up = u.copy()
                    up[j] += du
                    ucp, _, _ = self.evaluate(t, H, up, y0, ref0, ref1, True)
                    J[:, j] = ((up - ucp) - r) / du
            except FMICallException:
                break
            try:
                step = np.linalg.solve(J, r)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(step)):
                break
            u = u - step
        self.sP.restore()
        self.sC.restore()
        self.counts.rollbacks += 1
        return None

    def free(self) -> None:
        self.sP.free()
        self.sC.free()


INTERIOR = np.linspace(0.0, 1.0, 10)[1:-1]  # where the peak of ||q_tilde|| is also looked for


def interior_peak(y0: np.ndarray, y1: np.ndarray, ref0, ref1, t: float, H: float) -> tuple[float, float]:  # noqa: ANN001
    """max ||q_tilde|| (and its time) at 8 interior points of a macro step, on the Hermite cubics
    of q (through the plant's q, q_dot) and of q_d (through the reference) that the controller saw."""
    tau = INTERIOR * H
    powers = np.vstack([tau, tau**2 / 2.0, tau**3 / 6.0])          # Taylor terms of orders 1-3
    dq = hermite_derivatives(y0[2:4], y0[0:2], y1[2:4], y1[0:2], H)
    dd = hermite_derivatives(ref0[0], ref0[1], ref1[0], ref1[1], H)
    qt = (y0[2:4] - ref0[0])[:, None] + (dq - dd) @ powers       # (2, n)
    n = np.hypot(qt[0], qt[1])
    k = int(np.argmax(n))
    return float(n[k]), float(t + tau[k])


def run(cp: master.Coupled, traj, T: float, h_first: float, h_max: float,  # noqa: ANN001
        progress: Callable[[float], None] | None = None) -> tuple[np.ndarray, dict, Counts]:
    """Run [0, T]; the rows (results.COLUMNS, one per macro step) and the extrema."""
    nm = NewtonMaster(cp, traj)
    peak = (0.0, 0.0)
    try:
        y = nm.plant_outputs()
        qd, qd_dot = traj(0.0)
        nm.C.slave.setReal(nm.c_in, [*y[2:4], *y[4:6], *qd, *qd_dot])
        out = np.array(nm.C.slave.getReal(nm.c_out))
        u = out[:2].copy()
        rows = [_row(0.0, qd, qd_dot, y, out)]
        t, H, halvings = 0.0, h_first, 0
        while t < T * (1.0 - 1e-14):
            Hs = min(H, T - t)
            res = nm.macro_step(t, Hs, u, y)
            if res is None:
                halvings += 1
                nm.counts.halvings += 1
                if halvings > MAX_HALVINGS:
                    raise RunError(f"Newton master: no convergence at t = {t:.9g} s even with a macro step of "
                                   f"{Hs:.3g} s after {MAX_HALVINGS} halvings")
                H = Hs / 2.0
                continue
            halvings = 0
            y_start = y
            u, out, y = res
            peak = max(peak, interior_peak(y_start, y, traj(t), traj(t + Hs), t, Hs))
            t = t + Hs
            nm.counts.macro_steps += 1
            qd, qd_dot = traj(t)
            rows.append(_row(t, qd, qd_dot, y, out))
            if not np.all(np.isfinite(rows[-1])):
                raise RunError(f"Newton master: non-finite values at t = {t:.9g} s")
            H = min(2.0 * Hs, h_max)
            if progress is not None:
                progress(t)
    finally:
        nm.free()
    arr = np.array(rows)
    return arr, _extrema(arr, peak), nm.counts


def _row(t: float, qd: np.ndarray, qd_dot: np.ndarray, y: np.ndarray, out: np.ndarray) -> list[float]:
    q = y[2:4]
    return [t, qd[0], qd[1], qd_dot[0], qd_dot[1], q[0], q[1], y[0], y[1], y[4], y[5], out[0], out[1], out[2],
            out[3], math.hypot(q[0] - qd[0], q[1] - qd[1])]


def _extrema(arr: np.ndarray, interior: tuple[float, float]) -> dict:
    """Peaks at the macro-step ends; for ||q_tilde|| also inside the steps (interior_peak)."""
    col = {c: i for i, c in enumerate(COLUMNS)}
    n = arr[:, col["q_tilde_norm"]]
    k = int(np.argmax(n))
    peak = max((float(n[k]), float(arr[k, 0])), interior)
    return {"max_q_tilde_norm": peak[0], "t_max_q_tilde_norm": peak[1],
            "q_tilde_norm_T": float(n[-1]),
            "peak_abs_u_P": [float(np.max(np.abs(arr[:, col[f"u_P[{i}]"]]))) for i in (1, 2)],
            "peak_abs_I_P": [float(np.max(np.abs(arr[:, col[f"I_P[{i}]"]]))) for i in (1, 2)]}


def simulate(plan: master.CasePlan, h_first: float, h_max: float) -> master.Simulated:
    """One case with the Newton master; the same summary fields as master.simulate, plus counts."""
    t_wall = time.perf_counter()
    cp = master.initialise(plan, f"_{plan.index}")
    try:
        rows, ex, counts = run(cp, plan.make_trajectory(), plan.T, h_first, h_max)
    finally:
        warnings = [str(r) for f in (cp.plant, cp.controller) for r in f.log if r.status == 1]
        cp.free()
    wall = time.perf_counter() - t_wall
    ex["max_q_tilde_norm_deg"] = math.degrees(ex["max_q_tilde_norm"])
    ex["q_tilde_norm_T_deg"] = math.degrees(ex["q_tilde_norm_T"])
    summary = {
        "name": plan.name, "group": plan.group, "beta": plan.beta, "q_tilde0_deg": plan.q_tilde0_deg,
        "h": float(np.max(np.diff(rows[:, 0]))), "h_max": h_max, "h_lim": cp.h_lim, "coupling": "newton",
        "loop": "python", "h_note": plan.step_note,
        "h_first": h_first, "n_steps": counts.macro_steps, "us_per_step": wall / max(1, counts.macro_steps) * 1e6,
        "T": plan.T, "t_end": float(rows[-1, 0]), "wall_s": wall, "stride": 1, "rows": int(rows.shape[0]),
        "csv": Path(plan.csv).name, "plant_parameters": cp.plant_parameters,
        "controller_parameters": cp.controller_parameters, "q0": plan.q0, "q_d0": plan.q_d0,
        "u_bar": cp.u_hold, "I_P0": [cp.y0["I_P[1]"], cp.y0["I_P[2]"]], "tau_dist": plan.tau_dist,
        "trajectory": plan.trajectory_description, "extrema": ex, "warnings": warnings[:50],
        "counts": counts.__dict__,
    }
    return master.Simulated(summary, rows)
