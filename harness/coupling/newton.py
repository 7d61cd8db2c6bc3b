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
harness/newton_kernel.py, which calls the FMUs' own FMI functions; "python" the reference loop
in this file. Both use plain scalar double arithmetic written the same way (norms as
sqrt(a*a + b*b), the 2x2 Newton step by Cramer's rule, the kernel compiled without contraction
into fused multiply-adds), and the same reference values: q_d, q_d_dot come from the
trajectory's own (Python) evaluate(), in batches on the times the step policy will ask for if no
step fails (Reference), re-predicted after a halving.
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

from harness.coupling import master
from harness.coupling.master import PLANT_OUT, RunError
from harness.output.results import COLUMNS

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


class _State:
    """One reusable FMU-state buffer of an FMU (fmi2GetFMUstate overwrites it in place)."""

    def __init__(self, fmu) -> None:  # noqa: ANN001 (harness.fmu.Fmu)
        self.fmu = fmu
        self.ptr = ctypes.c_void_p()

    def _call(self, name: str, arg) -> None:  # noqa: ANN001
        s = self.fmu.slave
        try:
            ok = getattr(s, name)(s.component, arg) == 0
        except FMICallException:
            ok = False
        if not ok:
            raise RunError(f"{self.fmu.path.name}: {name} failed")

    def save(self) -> None:
        self._call("fmi2GetFMUstate", ctypes.byref(self.ptr))

    def restore(self) -> None:
        self._call("fmi2SetFMUstate", self.ptr)

    def free(self) -> None:
        s = self.fmu.slave
        if self.ptr.value:
            s.fmi2FreeFMUstate(s.component, ctypes.byref(self.ptr))


class NewtonMaster:
    """The Python reference loop's pieces (run() strings them together)."""

    def __init__(self, cp: master.Coupled, traj, T: float = 0.0, h_max: float = 0.0) -> None:  # noqa: ANN001
        """T, h_max: for the reference table's predicted times (0: only the times asked for)."""
        self.P, self.C = cp.plant, cp.controller
        self.traj = traj
        self.ref = Reference(traj, T, h_max)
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


def run(cp: master.Coupled, traj, T: float, h_first: float, h_max: float,  # noqa: ANN001
        progress: Callable[[float], None] | None = None, loop: str = "c") -> tuple[np.ndarray, dict, Counts]:
    """Run [0, T]; the rows (results.COLUMNS, one per macro step) and the extrema. loop: "c" the
    C kernel, "python" the reference loop (bitwise the same)."""
    if loop not in master.LOOPS:
        raise ValueError(f"loop {loop!r}: expected one of {', '.join(master.LOOPS)}")
    nm = NewtonMaster(cp, traj, T, h_max)
    try:
        y = nm.plant_outputs()
        ref = point_reference(traj, 0.0)
        nm.C.slave.setReal(nm.c_in, [y[2], y[3], y[4], y[5], *ref])
        out = list(nm.C.slave.getReal(nm.c_out))
        row0 = _row(0.0, ref, y, out)
        if loop == "python":
            rows, peak, counts = _run_python(nm, T, h_first, h_max, y, out, ref, row0, progress)
        else:
            rows, peak, counts = _run_c(nm, T, h_first, h_max, y, out, ref, row0, progress)
    finally:
        nm.free()
    return rows, _extrema(rows, peak), counts


def _run_python(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
                ref: Ref, row0: list[float], progress: Callable[[float], None] | None):  # noqa: ANN202
    rows = [row0]
    peak = (0.0, 0.0)
    u = (out[0], out[1])
    t, H, halvings = 0.0, h_first, 0
    t_stop = T * (1.0 - 1e-14)
    while t < t_stop:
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
        rows.append(row)
        if not all(math.isfinite(v) for v in row):
            raise _non_finite(t)
        H = min(2.0 * Hs, h_max)
        if progress is not None:
            progress(t)
    return np.array(rows), peak, nm.counts


def _run_c(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
           ref: Ref, row0: list[float], progress: Callable[[float], None] | None):  # noqa: ANN202
    from harness.coupling.kernels import newton as nk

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
    k = nk.Kernel(nm.P.slave, nm.C.slave, vrs, T, h_max, NEWTON_TOL, FD_REL, MAX_ITER, MAX_HALVINGS,
                  nm.ref.table, cb)
    st = k.st
    st.t, st.H = 0.0, h_first
    st.u[:] = out[:2]
    st.y[:] = y
    st.out[:] = out
    st.ref[:] = ref
    buf = np.empty((ROWS_BLOCK, nk.COLS))
    chunks = [np.array([row0])]
    try:
        while True:
            status, n = k.run(buf.ctypes.data, ROWS_BLOCK, ROWS_BLOCK)
            chunks.append(buf[:n].copy())
            if status == nk.NW_MORE:
                if progress is not None:
                    progress(st.t)
                continue
            if status == nk.NW_DONE:
                break
            if status == nk.NW_NO_CONVERGENCE:
                raise _no_convergence(st.err_t, st.err_H)
            if status == nk.NW_NON_FINITE:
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
    if progress is not None:
        progress(st.t)
    counts = Counts(plant_steps=st.plant_steps, controller_steps=st.controller_steps, rollbacks=st.rollbacks,
                    newton_iterations=st.newton_iterations, macro_steps=st.macro_steps,
                    halvings=st.halvings_total)
    return np.concatenate(chunks), (st.peak, st.t_peak), counts


def _row(t: float, ref: Ref, y, out) -> list[float]:  # noqa: ANN001
    """One row of results.COLUMNS (the kernel writes the same)."""
    return [t, ref[0], ref[1], ref[2], ref[3], y[2], y[3], y[0], y[1], y[4], y[5], out[0], out[1], out[2],
            out[3], _norm2(y[2] - ref[0], y[3] - ref[1])]


def _extrema(arr: np.ndarray, interior: tuple[float, float]) -> dict:
    """Peaks at the macro-step ends; for ||q_tilde|| also inside the steps (interior_peak)."""
    col = {c: i for i, c in enumerate(COLUMNS)}
    n = arr[:, col["q_tilde_norm"]]
    k = int(np.argmax(n))
    peak = max((float(n[k]), float(arr[k, 0])), (float(interior[0]), float(interior[1])))
    return {"max_q_tilde_norm": peak[0], "t_max_q_tilde_norm": peak[1],
            "q_tilde_norm_T": float(n[-1]),
            "peak_abs_u_P": [float(np.max(np.abs(arr[:, col[f"u_P[{i}]"]]))) for i in (1, 2)],
            "peak_abs_I_P": [float(np.max(np.abs(arr[:, col[f"I_P[{i}]"]]))) for i in (1, 2)]}


def recorded(t: np.ndarray, T: float, max_rows: int, max_dt: float, log_per_decade: int) -> np.ndarray:
    """Indices of the macro-step ends the CSV keeps (the explicit master's rule, for variable
    steps): the first and the last, and each one at least min(max_dt, T/max_rows) after the last
    kept one, or at least the factor 10^(1/log_per_decade) later in time (so the short first
    steps, log-spaced in time, are all there). Extrema are taken over every step regardless."""
    dt = min(max_dt, T / max_rows)
    grow = 10.0 ** (1.0 / log_per_decade)
    keep = [0]
    last = float(t[0])
    for k in range(1, len(t) - 1):
        tk = float(t[k])
        if tk - last >= dt or tk >= grow * last:
            keep.append(k)
            last = tk
    if len(t) > 1:
        keep.append(len(t) - 1)
    return np.asarray(keep, dtype=np.int64)


def simulate(plan: master.CasePlan, h_first: float, h_max: float, record_every_step: bool = False) -> master.Simulated:
    """One case with the Newton master; the same summary fields as master.simulate, plus counts.
    The rows: the recorded macro-step ends (recorded()), or every one with record_every_step."""
    t_wall = time.perf_counter()
    cp = master.initialise(plan, f"_{plan.index}")
    try:
        rows, ex, counts = run(cp, plan.make_trajectory(), plan.T, h_first, h_max, loop=plan.loop)
    finally:
        warnings = [str(r) for f in (cp.plant, cp.controller) for r in f.log if r.status == 1]
        cp.free()
    wall = time.perf_counter() - t_wall
    ex["max_q_tilde_norm_deg"] = math.degrees(ex["max_q_tilde_norm"])
    ex["q_tilde_norm_T_deg"] = math.degrees(ex["q_tilde_norm_T"])
    h_longest = float(np.max(np.diff(rows[:, 0])))
    if not record_every_step:
        rows = rows[recorded(rows[:, 0], plan.T, plan.max_rows, plan.max_dt, plan.log_per_decade)]
    summary = {
        "name": plan.name, "group": plan.group, "beta": plan.beta, "q_tilde0_deg": plan.q_tilde0_deg,
        "h": h_longest, "h_max": h_max, "h_lim": cp.h_lim, "coupling": "newton",
        "loop": plan.loop, "h_note": plan.step_note,
        "h_first": h_first, "n_steps": counts.macro_steps, "us_per_step": wall / max(1, counts.macro_steps) * 1e6,
        "T": plan.T, "t_end": float(rows[-1, 0]), "wall_s": wall, "stride": 1, "rows": int(rows.shape[0]),
        "csv": Path(plan.csv).name, "plant_parameters": cp.plant_parameters,
        "controller_parameters": cp.controller_parameters, "q0": plan.q0, "q_d0": plan.q_d0,
        "u_bar": cp.u_hold, "I_P0": [cp.y0["I_P[1]"], cp.y0["I_P[2]"]], "tau_dist": plan.tau_dist,
        "trajectory": plan.trajectory_description, "extrema": ex, "warnings": warnings[:50],
        "counts": counts.__dict__,
    }
    return master.Simulated(summary, rows)
