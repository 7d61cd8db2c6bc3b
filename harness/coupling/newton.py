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
  An FMU call failing (status > 1) or a non-finite residual or Newton step inside the iteration
  is a non-convergence; a failing fmi2GetFMUstate / fmi2SetFMUstate stops the run.

Step policy: H starts at h_first and doubles after each accepted step up to h_max (and never
past T); a step whose Newton iteration does not converge in MAX_ITER iterations is rolled back
and halved, at most MAX_HALVINGS times in a row; then the run stops with a clear error.

What it models: the explicit master is a digital implementation sampled at 1/h; this one
approximates the continuous-time closed loop that Theorem 2 is about (the controller sees the
continuous q(t), reconstructed by the master from the plant's q and q_dot at the step ends; the
control law itself never uses q_dot). Extrema are taken at the macro-step ends; the peak of
||q_tilde|| also at 8 interior points k/9 of each step, on the cubics the controller saw.

Two implementations of the loop, selected by CasePlan.loop, with bitwise the same rows, extrema
and counts (tests/test_newton.py): "c" (default) the C kernel harness/coupling/kernels/newton.c through
harness/coupling/kernels/newton.py, which calls the FMUs' own FMI functions; "python" the reference loop
in this file. Both use plain scalar double arithmetic written the same way (norms as
sqrt(a*a + b*b), the 2x2 Newton step by Cramer's rule, the kernel compiled without contraction
into fused multiply-adds), and the same reference values: q_d, q_d_dot come from the
trajectory's own (Python) evaluate(), in batches on the times the step policy will ask for if no
step fails (Reference), re-predicted after a halving.
"""
from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from harness.coupling.base import Scheme
from harness.coupling.limits import h_limit
from harness.coupling.kernels import newton as nk
from harness.observe.block import recorded_rows_block
from harness.observe.observers import Observer
from harness.system.errors import RunError
from harness.system.fmu import FMICallException, Fmu
from harness.system.layout import CTRL_IN, CTRL_OUT, PLANT_IN, PLANT_OUT
from harness.system.pair import Coupled
from harness.system.plan import CasePlan

NEWTON_TOL = 1e-5
MAX_ITER = 8
MAX_HALVINGS = 12
FD_REL = 1e-3
REF_CAP = 4096      # entries of the reference table (times predicted at a time)
ROWS_BLOCK = 4096   # macro steps per call of the C kernel (rows buffer, progress)
INTERIOR = tuple(k / 9.0 for k in range(1, 9))  # where the peak of ||q_tilde|| is also looked for

Ref = tuple[float, float, float, float]  # q_d[1], q_d[2], q_d_dot[1], q_d_dot[2]


@dataclass
class Counts:
    plant_steps: int = 0
    controller_steps: int = 0
    rollbacks: int = 0
    newton_iterations: int = 0
    macro_steps: int = 0
    halvings: int = 0


def hermite(y0: float, v0: float, y1: float, v1: float, H: float) -> tuple[float, float, float]:
    """Derivatives of orders 1-3 at the start of the cubic through (y0, v0) and (y1, v1) over H
    (the kernel's hermite(), operation for operation)."""
    a2 = (3.0 * (y1 - y0) / H - 2.0 * v0 - v1) / H
    a3 = (2.0 * (y0 - y1) / H + v0 + v1) / (H * H)
    return v0, 2.0 * a2, 6.0 * a3


def hermite_derivatives(y0: np.ndarray, v0: np.ndarray, y1: np.ndarray, v1: np.ndarray,
                        H: float) -> np.ndarray:
    """hermite() for vectors; shape (n, 3)."""
    return np.array([hermite(float(a), float(b), float(c), float(d), H) for a, b, c, d in zip(y0, v0, y1, v1)])


def _norm2(a: float, b: float) -> float:
    return math.sqrt(a * a + b * b)


def point_reference(traj, t: float) -> Ref:  # noqa: ANN001
    qd, qdd = traj(t)
    return float(qd[0]), float(qd[1]), float(qdd[0]), float(qdd[1])


class Reference:
    """q_d, q_d_dot at the macro-step ends, from the trajectory's evaluate() in batches: on a miss
    (an attempted step (t, H) whose end t + H is not in the table) the times the step policy
    will ask for from there if no step fails are predicted (times()), then evaluated (evaluate()).
    The C kernel does the same lookup and prediction on the same table and calls evaluate()."""

    def __init__(self, traj, T: float, h_max: float, cap: int | None = None) -> None:  # noqa: ANN001
        self.traj, self.T, self.h_max = traj, T, h_max
        self.table = np.zeros((cap or REF_CAP, 5))   # t, q_d[1], q_d[2], q_d_dot[1], q_d_dot[2]
        self.n = self.cur = 0

    def times(self, t: float, H: float) -> int:
        """Fill the time column from an attempted step (t, H) (the kernel's ref_fill())."""
        tab, cap, T, h_max = self.table, self.table.shape[0], self.T, self.h_max
        t_stop = T * (1.0 - 1e-14)
        t1 = t + H
        Hn = min(2.0 * H, h_max)
        tab[0, 0] = t1
        n = 1
        while n < cap and t1 < t_stop:
            Hs = min(Hn, T - t1)
            t1 = t1 + Hs
            tab[n, 0] = t1
            n += 1
            Hn = min(2.0 * Hs, h_max)
        return n

    def evaluate(self, n: int) -> None:
        """q_d, q_d_dot at the first n times of the table."""
        qd, qdd = self.traj.evaluate(self.table[:n, 0].copy())
        self.table[:n, 1:3] = qd
        self.table[:n, 3:5] = qdd

    def at(self, t: float, H: float) -> Ref:
        """q_d, q_d_dot at t + H (the kernel's ref_at())."""
        t1 = t + H
        tab = self.table
        while self.cur < self.n and tab[self.cur, 0] < t1:
            self.cur += 1
        if not (self.cur < self.n and tab[self.cur, 0] == t1):
            self.n, self.cur = 0, 0
            n = self.times(t, H)
            self.evaluate(n)
            self.n = n
        e = tab[self.cur]
        return float(e[1]), float(e[2]), float(e[3]), float(e[4])


class FmuState:
    """One reusable FMU-state buffer of an FMU (fmi2GetFMUstate overwrites it in place)."""

    def __init__(self, fmu: Fmu) -> None:
        self.fmu = fmu
        self.ptr = ctypes.c_void_p()

    def save(self) -> None:
        if not self.fmu.save_state(self.ptr):
            raise RunError(f"{self.fmu.path.name}: fmi2GetFMUstate failed")

    def restore(self) -> None:
        if not self.fmu.restore_state(self.ptr):
            raise RunError(f"{self.fmu.path.name}: fmi2SetFMUstate failed")

    def free(self) -> None:
        self.fmu.free_state(self.ptr)


class NewtonMaster:
    """The Python reference loop's pieces (run() strings them together)."""

    def __init__(self, cp: Coupled, traj, T: float = 0.0, h_max: float = 0.0) -> None:  # noqa: ANN001
        """T, h_max: for the reference table's predicted times (0: only the times asked for)."""
        self.P, self.C = cp.plant, cp.controller
        self.traj = traj
        self.ref = Reference(traj, T, h_max)
        self.counts = Counts()
        self.sP, self.sC = FmuState(self.P), FmuState(self.C)
        self.p_out = self.P.vrs(PLANT_OUT)            # q_dot, q, I_P
        self.p_u = self.P.vrs(PLANT_IN)
        self.c_in = self.C.vrs(CTRL_IN)        # q, I_P, q_d, q_d_dot
        self.c_out = self.C.vrs(CTRL_OUT)
        q1, q2 = self.C.vr["q[1]"], self.C.vr["q[2]"]
        d1, d2 = self.C.vr["q_d[1]"], self.C.vr["q_d[2]"]
        self.c_der_vr = [q1, q1, q1, q2, q2, q2, d1, d1, d1, d2, d2, d2]
        self.c_der_order = [1, 2, 3] * 4

    # -- one evaluation of C(u) over [t, t + H] from the saved states
    def plant_outputs(self) -> list[float]:
        return list(self.P.slave.getReal(self.p_out))

    def evaluate(self, t: float, H: float, u, y0, ref0: Ref, ref1: Ref, rollback: bool):  # noqa: ANN001, ANN201
        """(u_P of the controller, its outputs, the plant's outputs y(t + H))."""
        if rollback:
            self.sP.restore()
            self.sC.restore()
            self.counts.rollbacks += 1
        self.P.slave.setReal(self.p_u, [u[0], u[1]])
        self.P.slave.doStep(t, H, 0)
        self.counts.plant_steps += 1
        y1 = list(self.P.slave.getReal(self.p_out))
        der = [*hermite(y0[2], y0[0], y1[2], y1[0], H), *hermite(y0[3], y0[1], y1[3], y1[1], H),
               *hermite(ref0[0], ref0[2], ref1[0], ref1[2], H), *hermite(ref0[1], ref0[3], ref1[1], ref1[3], H)]
        self.C.slave.setRealInputDerivatives(self.c_der_vr, self.c_der_order, der)
        self.C.slave.doStep(t, H, 0)
        self.counts.controller_steps += 1
        self.C.slave.setReal(self.c_in, [y1[2], y1[3], y1[4], y1[5], *ref1])
        out = list(self.C.slave.getReal(self.c_out))
        return out[:2], out, y1

    def macro_step(self, t: float, H: float, u, y0, ref0: Ref | None = None):  # noqa: ANN001, ANN201
        """Newton on r(u) = u - C(u) from u; returns (u, controller outputs, y(t+H)) or None
        (ref0: q_d, q_d_dot at t; default: from the trajectory)."""
        if ref0 is None:
            ref0 = point_reference(self.traj, t)
        ref1 = self.ref.at(t, H)
        self.sP.save()
        self.sC.save()
        u0, u1 = float(u[0]), float(u[1])
        rollback = False
        for _ in range(MAX_ITER):
            self.counts.newton_iterations += 1
            try:  # an FMU refusing a wild iterate is a non-convergence: roll back and halve
                uc, out, y1 = self.evaluate(t, H, (u0, u1), y0, ref0, ref1, rollback)
                rollback = True
                r0, r1 = u0 - uc[0], u1 - uc[1]
                if not (math.isfinite(r0) and math.isfinite(r1)):
                    break
                if _norm2(r0, r1) <= NEWTON_TOL * (1.0 + _norm2(u0, u1)):
                    return (u0, u1), out, y1
                J = [[0.0, 0.0], [0.0, 0.0]]
                for j in range(2):
                    up = [u0, u1]
                    du = FD_REL * (1.0 + abs(up[j]))
                    up[j] = up[j] + du
                    ucp, _, _ = self.evaluate(t, H, up, y0, ref0, ref1, True)
                    J[0][j] = ((up[0] - ucp[0]) - r0) / du
                    J[1][j] = ((up[1] - ucp[1]) - r1) / du
            except FMICallException:
                break
            det = J[0][0] * J[1][1] - J[0][1] * J[1][0]
            if det == 0.0:
                break
            s0 = (J[1][1] * r0 - J[0][1] * r1) / det
            s1 = (J[0][0] * r1 - J[1][0] * r0) / det
            if not (math.isfinite(s0) and math.isfinite(s1)):
                break
            u0, u1 = u0 - s0, u1 - s1
        self.sP.restore()
        self.sC.restore()
        self.counts.rollbacks += 1
        return None

    def free(self) -> None:
        self.sP.free()
        self.sC.free()


def interior_peak(y0, y1, ref0: Ref, ref1: Ref, t: float, H: float) -> tuple[float, float]:  # noqa: ANN001
    """max ||q_tilde|| (and its time) at 8 interior points of a macro step, on the Hermite cubics
    of q (through the plant's q, q_dot) and of q_d (through the reference) that the controller
    saw (the kernel's interior_peak(), operation for operation)."""
    e0, c1, c2, c3 = [], [], [], []
    for i in range(2):
        dq = hermite(y0[2 + i], y0[i], y1[2 + i], y1[i], H)
        dd = hermite(ref0[i], ref0[2 + i], ref1[i], ref1[2 + i], H)
        e0.append(y0[2 + i] - ref0[i])
        c1.append(dq[0] - dd[0])
        c2.append(dq[1] - dd[1])
        c3.append(dq[2] - dd[2])
    best, t_best = 0.0, 0.0
    for k, s in enumerate(INTERIOR):
        tau = s * H
        p2, p3 = tau * tau / 2.0, tau * tau * tau / 6.0
        qt0 = e0[0] + ((c1[0] * tau + c2[0] * p2) + c3[0] * p3)
        qt1 = e0[1] + ((c1[1] * tau + c2[1] * p2) + c3[1] * p3)
        n = _norm2(qt0, qt1)
        if k == 0 or n > best:
            best, t_best = n, t + tau
    return best, t_best


def _no_convergence(t: float, Hs: float) -> RunError:
    return RunError(f"Newton master: no convergence at t = {t:.9g} s even with a macro step of "
                    f"{Hs:.3g} s after {MAX_HALVINGS} halvings")


def _non_finite(t: float) -> RunError:
    return RunError(f"Newton master: non-finite values at t = {t:.9g} s")


def _run_python(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
                ref: Ref, feed: _Feed) -> tuple[tuple[float, float], Counts]:
    pending: list[list[float]] = []
    peak = (0.0, 0.0)
    u = (out[0], out[1])
    t, H, halvings = 0.0, h_first, 0
    t_stop = T * (1.0 - 1e-14)
    while t < t_stop:
        if len(pending) >= ROWS_BLOCK:
            feed.rows(np.array(pending), final=False)
            pending = []
        Hs = min(H, T - t)
        res = nm.macro_step(t, Hs, u, y, ref)
        if res is None:
            halvings += 1
            nm.counts.halvings += 1
            if halvings > MAX_HALVINGS:
                raise _no_convergence(t, Hs)
            H = Hs / 2.0
            continue
        halvings = 0
        ref1 = nm.ref.at(t, Hs)  # the entry macro_step used
        u, out, y1 = res
        n, tn = interior_peak(y, y1, ref, ref1, t, Hs)
        if n > peak[0] or (n == peak[0] and tn > peak[1]):
            peak = (n, tn)
        t = t + Hs
        nm.counts.macro_steps += 1
        y, ref = y1, ref1
        row = _row(t, ref, y, out)
        pending.append(row)
        if not all(math.isfinite(v) for v in row):
            feed.failed(np.array(pending))
            raise _non_finite(t)
        H = min(2.0 * Hs, h_max)
    feed.rows(np.array(pending).reshape(-1, nk.COLS), final=True)
    return peak, nm.counts


def _run_c(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
           ref: Ref, feed: _Feed) -> tuple[tuple[float, float], Counts]:
    failures: list[BaseException] = []

    def ref_eval(n: int) -> int:
        try:
            nm.ref.evaluate(n)
            return 0
        except BaseException as exc:  # noqa: BLE001 (re-raised below, after the kernel returned)
            failures.append(exc)
            return 1

    cb = nk.REF_EVAL(ref_eval)
    vrs = {"vr_pout": nm.p_out, "vr_pu": nm.p_u, "vr_cin": nm.c_in, "vr_cout": nm.c_out,
           "vr_cder": nm.c_der_vr, "der_order": nm.c_der_order}
    k = nk.Kernel(nm.P, nm.C, vrs, T, h_max, NEWTON_TOL, FD_REL, MAX_ITER, MAX_HALVINGS, nm.ref.table, cb)
    st = k.st
    st.t, st.H = 0.0, h_first
    st.u[:] = out[:2]
    st.y[:] = y
    st.out[:] = out
    st.ref[:] = ref
    buf = np.empty((ROWS_BLOCK, nk.COLS))
    pending = np.empty((0, nk.COLS))   # held back one call, so that the last non-empty one is final
    try:
        while True:
            status, n = k.run(buf.ctypes.data, ROWS_BLOCK, ROWS_BLOCK)
            if status in (nk.NW_MORE, nk.NW_DONE) and n:
                feed.rows(pending, final=False)
                pending = buf[:n].copy()
            if status == nk.NW_MORE:
                continue
            if status == nk.NW_DONE:
                break
            if status == nk.NW_NO_CONVERGENCE:
                raise _no_convergence(st.err_t, st.err_H)
            if status == nk.NW_NON_FINITE:
                feed.rows(pending, final=False)
                feed.failed(buf[:n].copy())
                raise _non_finite(st.err_t)
            if status == nk.NW_STATE_FAILED:
                fmu = (nm.P, nm.C)[st.err_fmu]
                raise RunError(f"{fmu.path.name}: fmi2{('Get', 'Set')[st.err_call]}FMUstate failed")
            if status == nk.NW_REF_FAILED and failures:
                raise failures[0]
            raise RunError(f"Newton kernel: unexpected status {status}")
    finally:
        k.release()
        del cb
    feed.rows(pending, final=True)
    counts = Counts(plant_steps=st.plant_steps, controller_steps=st.controller_steps, rollbacks=st.rollbacks,
                    newton_iterations=st.newton_iterations, macro_steps=st.macro_steps,
                    halvings=st.halvings_total)
    return (st.peak, st.t_peak), counts


def _row(t: float, ref: Ref, y, out) -> list[float]:  # noqa: ANN001
    """One row of layout.COLUMNS (the kernel writes the same)."""
    return [t, ref[0], ref[1], ref[2], ref[3], y[2], y[3], y[0], y[1], y[4], y[5], out[0], out[1], out[2],
            out[3], _norm2(y[2] - ref[0], y[3] - ref[1])]


class Newton(Scheme):
    """The strong-coupling scheme (this module's docstring)."""

    name = "newton"
    fixed_steps = False
    description = ("newton: implicit coupling solved by Newton with rollback, controller inputs as cubic "
                   "Hermite curves over each macro step (approximates the continuous-time closed loop)")

    def limit(self, cp: Coupled) -> float:
        """No stability limit of its own: the explicit h_lim is the unit of its macro steps."""
        return h_limit(cp.L, cp.R, cp.gamma_I)

    def plan(self, plan: CasePlan, cp: Coupled) -> None:
        plan.h_lim = self.limit(cp)
        max_factor = float(plan.step.get("newton_max_factor", 1000.0))
        max_h = plan.step.get("newton_max_h", 3e-3)
        if plan.h_requested is not None:
            # a fixed macro step: the first step too (halved on non-convergence, then doubled back)
            plan.h = min(plan.h_requested, plan.T)
            plan.options = {"fixed": True, "h_first": plan.h}
            plan.n_steps = max(1, math.ceil(plan.T / plan.h))
            plan.step_note = (f"Newton, fixed macro step h = {plan.h:.6g} s = {plan.h / plan.h_lim:.4g} h_lim "
                              f"(halved where Newton does not converge)")
        else:  # macro steps grow from h_lim to max_factor h_lim (<= max_h)
            cap = math.inf if max_h is None else float(max_h)
            plan.h = min(max_factor * plan.h_lim, cap, plan.T)
            plan.options = {"fixed": False, "h_first": min(plan.h_lim, plan.h)}
            plan.n_steps = max(1, math.ceil(plan.T / plan.h))  # at least: the policy starts small
            plan.step_note = (f"Newton, macro steps from h_lim up to {plan.h / plan.h_lim:.4g} h_lim "
                              f"(min({max_factor:g} h_lim, {cap:g} s))")
        plan.stride = 1

    def run(self, cp: Coupled, plan: CasePlan, observers: Observer) -> dict[str, Any]:
        """Run [0, T]: the rows (one per macro step) through the observers, block by block."""
        self.check_loop(plan)
        T, h_max = plan.T, plan.h
        h_first = plan.options.get("h_first", min(plan.h_lim, plan.h))
        traj = plan.make_trajectory()
        nm = NewtonMaster(cp, traj, T, h_max)
        feed = _Feed(observers)
        try:
            y = nm.plant_outputs()
            ref = point_reference(traj, 0.0)
            nm.C.slave.setReal(nm.c_in, [y[2], y[3], y[4], y[5], *ref])
            out = list(nm.C.slave.getReal(nm.c_out))
            feed.rows(np.array([_row(0.0, ref, y, out)]), final=T <= 0.0)
            run = _run_python if plan.loop == "python" else _run_c
            peak, counts = run(nm, T, h_first, h_max, y, out, ref, feed)
        finally:
            nm.free()
        observers.peak_inside(*peak)
        return {"h": feed.h_longest, "h_first": h_first, "h_max": h_max, "t_end": feed.t_end,
                "n_steps": counts.macro_steps, "counts": counts.__dict__}


class _Feed:
    """Hands the rows of a run to the observers as blocks (the row index is the macro step)."""

    def __init__(self, observers: Observer) -> None:
        self.observers = observers
        self.k = 0
        self.t_end = 0.0
        self.h_longest = 0.0

    def rows(self, rows: np.ndarray, final: bool) -> None:
        if not len(rows):
            return
        t = rows[:, 0]
        if self.k:
            self.h_longest = max(self.h_longest, float(t[0]) - self.t_end)
        if len(t) > 1:
            self.h_longest = max(self.h_longest, float(np.max(np.diff(t))))
        b = recorded_rows_block(rows, self.k, final, len(rows) if self.k else len(rows) - 1)
        self.observers.block(b)
        self.k += len(rows)
        self.t_end = float(t[-1])

    def failed(self, rows: np.ndarray) -> None:
        """Rows ending in a non-finite one: the divergence guard's look at them."""
        if len(rows):
            b = recorded_rows_block(rows, self.k, False, 0)
            b.valid = len(rows)
            self.observers.block_failed(b)
