"""The explicit coupling schemes: Gauss-Seidel and Jacobi, at a fixed communication step h.

Gauss-Seidel (the order from the declared dependencies in ModelStructure: the plant's outputs do
not depend on its inputs, the controller's u_P depends on all of its inputs). At each
communication point t_k = k h (computed as k * h, never accumulated):

    1. read the plant's outputs y(t_k) = q, q_dot, I_P
    2. set q, I_P and the reference q_d(t_k), q_d_dot(t_k) on the controller
    3. read the controller's u_P(t_k) (direct feedthrough: computed from the inputs just set)
    4. set u_P(t_k) on the plant
    5. step the controller and the plant from t_k to t_k + h (inputs held: a zero-order hold)

A sampled-data loop with a zero-order hold on every signal that crosses the interface. It closes
a current feedback u = -gamma_I I around the armature L dI/dt = -R I + u through the hold: over
one step I_{k+1} = (e^{-Rh/L} - (gamma_I/R)(1 - e^{-Rh/L})) I_k, and the factor stays above -1
only for

    h < h_lim = min over joints of (L_i / R_i) ln((gamma_I + R_i) / (gamma_I - R_i)),

L, R the PLANT's (true) values, gamma_I the controller's calculated parameter (read after its
initialisation): about 10 us at beta = 2, 0.8 us at beta = 10 (inf when gamma_I <= R; the
default h is then DEFAULT_H_NO_LIMIT). The default step is h_fraction * h_lim (0.5), rounded
DOWN to T / n with n an integer; a requested h above h_lim is refused unless allow_unstable.

Jacobi, libcosim's scheme: at t_k the plant gets the u_P the controller gives from its state at
t_k and its inputs of t_{k-1} (read before its inputs are updated; at t_0 this is u_P(0)), so the
controller's answer to y(t_k) reaches the plant one step late; the buffer still records the
controller's u_P after its inputs of t_k are set. The current then follows
I_{k+1} = a I_k - b I_{k-1}, a = e^{-Rh/L}, b = (gamma_I/R)(1 - a): z^2 - a z + b = 0 has both
roots in the unit circle iff |b| < 1 and |a| < 1 + b (Jury); with 0 < a < 1, b > 0 that is b < 1:

    h < h_lim_J = min_i (L_i/R_i) ln(gamma_I/(gamma_I - R_i))   (about L/gamma_I, half of h_lim)

The loop calls the FMUs' fmi2GetReal/fmi2SetReal/fmi2DoStep (FMI 3.0: fmi3GetFloat64/
fmi3SetFloat64/fmi3DoStep; either FMU may be of either version) with precomputed value-reference
arrays and pointers into one block buffer (layout.BUF_COLS), BLOCK steps at a time. Two
implementations of the block, by plan.loop: "c" the C kernel (kernels/fastloop.c), which makes
exactly the same FMI calls in the same order into the same buffer and while stepping copies the
reference in and takes each column's max |value| and every row's ||q_tilde|| with numpy's
operations; "python" the reference loop here (python_block). Both give bitwise the same rows,
and a failing call is reported identically by both (row, call index 0..5, status). Each block
then goes to the observers (divergence guard, extrema, recorder, progress).
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from harness.coupling.base import Scheme, choose_step, sampled_step
from harness.coupling.limits import h_limit, h_limit_delayed, h_limit_jacobi
from harness.coupling.kernels import fastloop
from harness.coupling.kernels.build import KernelError
from harness.observe.block import Block
from harness.observe.observers import Observer, recording_stride
from harness.system import trajectory as trajmod
from harness.system.errors import InputError, RunError
from harness.system.fmu import STATUS_NAMES, Fmu
from harness.system.layout import CTRL_IN, CTRL_OUT, DRIVE_LAYOUT, IDEAL_LAYOUT, PLANT_IN, BufferLayout
from harness.system.pair import Coupled
from harness.system.plan import CasePlan

BLOCK = 8192                 # steps per block of the hot loop

# the FMI calls of one step, by the index the loops report (0..5): (plant?, role; Fmu.function_name)
CALLS = ((True, "get"), (False, "set"), (False, "get"), (True, "set"), (False, "step"), (True, "step"))


def raw_functions(fmu: Fmu) -> tuple[Any, Any, Any]:
    """The FMU's get, set and doStep (fmi2GetReal / fmi3GetFloat64, ...) of its loaded library as
    ctypes prototypes that take plain integer addresses, with FMI 2.0's signatures
    (Fmu.raw_calls): the same C functions fmpy calls, without ctypes' per-call pointer type
    checks (about 15 % of the loop's time)."""
    return fmu.raw_calls()


def reference_rows(traj: trajmod.Trajectory, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q_d and q_d_dot at the times ts as C-contiguous (2, len(ts)) arrays (the kernel's input):
    bitwise traj.evaluate(ts) transposed (tests/test_fastpath.py)."""
    qd, qdd = traj.evaluate_rows(ts)
    return np.ascontiguousarray(qd, dtype=float), np.ascontiguousarray(qdd, dtype=float)


@dataclass
class Failure:
    j: int          # row of the block
    call: int       # index into CALLS
    status: int


class Explicit(Scheme):
    fixed_steps = True
    jacobi = False
    phrase = "explicit"

    def limit(self, cp: Coupled) -> float:
        """h_lim of the sampled current loop; the controller's delay_samples delays it further."""
        delay = int(self.jacobi) + int(cp.controller_parameters.get("delay_samples", 0.0))
        if delay <= 1:   # the closed forms, as they always were
            return (h_limit_jacobi if delay else h_limit)(cp.L, cp.R, cp.gamma_I)
        return h_limit_delayed(cp.L, cp.R, cp.gamma_I, delay)

    def plan(self, plan: CasePlan, cp: Coupled) -> None:
        plan.h_lim = self.limit(cp)
        if plan.sample_period is not None:   # a sampled drive: one step per sample
            plan.h, plan.n_steps, plan.step_note, warnings = sampled_step(plan.T, plan.sample_period, plan.h_lim,
                                                                          plan.name, self.phrase)
            plan.warnings += warnings
        else:
            plan.h, plan.n_steps, plan.step_note = choose_step(plan.T, plan.h_lim, plan.h_requested,
                                                               plan.h_fraction, plan.allow_unstable, plan.name,
                                                               self.phrase)
        plan.stride = recording_stride(plan.T, plan.h, plan.max_rows, plan.max_dt)

    def divergence_hint(self, plan: CasePlan) -> str:
        if plan.h > plan.h_lim:
            return f"; h = {plan.h:.4g} s is {plan.h / plan.h_lim:.3g} x h_lim = {plan.h_lim:.4g} s"
        return ""

    def partial(self, call: int, lay: BufferLayout = IDEAL_LAYOUT) -> tuple[str, ...]:
        """The columns of a row already valid when its call `call` failed: the plant's outputs after
        call 0, the controller's after its get (Jacobi's call 3 comes before that row)."""
        ctrl_from = 4 if self.jacobi else 3
        return (lay.plant_out if call >= 1 else ()) + (CTRL_OUT if call >= ctrl_from else ())

    @staticmethod
    def layout(plan: CasePlan) -> BufferLayout:
        """The buffer row: on a drive the controller reads the sensors' q_m, I_m (layout.SENSED)."""
        return DRIVE_LAYOUT if plan.drive else IDEAL_LAYOUT

    def run(self, cp: Coupled, plan: CasePlan, observers: Observer,
            block_hook: Callable[[int, np.ndarray, Any], None] | None = None) -> dict[str, Any]:
        """block_hook(k0, the raw block buffer, failure or None): a test's view of each block before
        any observer sees it."""
        self.check_loop(plan)
        P, C = cp.plant, cp.controller
        n, h = plan.n_steps, plan.h
        traj = plan.make_trajectory()
        lay = self.layout(plan)
        BUF, W, PLANT_OUT = lay.index, lay.width, lay.plant_out
        N = min(BLOCK, n + 1)
        buf = (ctypes.c_double * (N * W))()
        arr = np.ctypeslib.as_array(buf).reshape(N, W)
        base = ctypes.addressof(buf)
        kern = None
        if plan.loop == "c":
            try:
                kern = fastloop.Kernel(P, C, (P.vrs(PLANT_OUT), C.vrs(CTRL_IN), C.vrs(CTRL_OUT), P.vrs(PLANT_IN)),
                                       W, (lay.off_pout, lay.off_cin, lay.off_cout, 0), h, self.jacobi)
            except KernelError as exc:
                raise InputError(f"{plan.name}: {exc}") from None
            # the kernel copies the reference into the rows and takes the per-block abs-maxima and
            # ||q_tilde|| while stepping (the Python loop's numpy passes below, bitwise the same)
            kern.with_stats(lay.off_ref, (BUF["q[1]"], BUF["q[2]"]), (BUF["q_d[1]"], BUF["q_d[2]"]), N)
            k_amax = np.ctypeslib.as_array(kern.amax)
            k_nrm = np.ctypeslib.as_array(kern.nrm)
        else:
            py_block = self.python_block(cp, h, arr, base, N, lay)
        i_q, i_qd = (BUF["q[1]"], BUF["q[2]"]), (BUF["q_d[1]"], BUF["q_d[2]"])
        k0 = 0
        while k0 <= n:
            k1 = min(k0 + N, n + 1)          # rows k0 .. k1-1; row n is the final point (no step)
            m = k1 - k0
            ks = np.arange(k0, k1, dtype=np.int64)
            ts = ks * h                      # t_k = k h, exactly as k * h
            steps = m if k1 <= n else m - 1  # full steps in this block
            blk = arr[:m]
            if kern is not None:
                qd, qdd = reference_rows(traj, ts)
                r = kern.block_stats(k0, m, steps, base, qd.ctypes.data, qdd.ctypes.data, m)
                failed = None if r is None else Failure(int(r.j), int(r.call), int(r.status))
                amax, nrm, jm = k_amax, k_nrm[:m], int(kern.stats.j_max)
                valid = m if failed is None else failed.j
            else:
                qd, qdd = traj.evaluate(ts)
                arr[:m, lay.off_ref:lay.off_ref + 2] = qd
                arr[:m, lay.off_ref + 2:lay.off_ref + 4] = qdd
                failed = py_block(steps, m, ts.tolist())
                valid = m if failed is None else failed.j
                # one pass for the divergence check and the peaks: NaN propagates into the maxima
                amax = np.abs(blk[:valid, :W]).max(axis=0) if valid else np.zeros(W)
                e1 = blk[:, i_q[0]] - blk[:, i_qd[0]]
                e2 = blk[:, i_q[1]] - blk[:, i_qd[1]]
                nrm = np.sqrt(e1 * e1 + e2 * e2)
                jm = int(np.argmax(nrm))
            if block_hook is not None:
                block_hook(k0, blk.copy(), None if failed is None else (failed.j, failed.call, failed.status))
            b = Block(t=ts, k=ks, rows=blk, index=BUF, amax=amax, q_tilde_norm=nrm, j_max=jm, valid=valid,
                      final=k1 == n + 1 and failed is None, steps=steps, t_done=float(ts[-1]),
                      partial=() if failed is None else self.partial(failed.call, lay), csv_cols=lay.csv_from_buf)
            if failed is not None:
                observers.block_failed(b)   # a runaway value before the failure is the better diagnosis
                plant, role = CALLS[failed.call]
                who = P if plant else C
                raise RunError(f"{plan.name}: the {'plant' if plant else 'controller'} FMU's {who.function_name(role)} "
                               f"returned {STATUS_NAMES.get(failed.status, failed.status)} at "
                               f"t = {float(ts[failed.j]):.9g} s (step {k0 + failed.j}): {who.last_error()}")
            observers.block(b)
            k0 = k1
        return {"h_first": h, "h_max": h, "t_end": n * h,
                "counts": {"plant_steps": n, "controller_steps": n, "macro_steps": n, "rollbacks": 0,
                           "newton_iterations": 0, "halvings": 0}}

    def python_block(self, cp: Coupled, h: float, arr: np.ndarray, base: int, N: int,
                     lay: BufferLayout = IDEAL_LAYOUT) -> Callable:
        """The reference loop over one block (the C kernel makes exactly these calls)."""
        P, C = cp.plant, cp.controller
        W, n_pout = lay.width, len(lay.plant_out)
        p_pout = [base + 8 * (W * j + lay.off_pout) for j in range(N)]
        p_cin = [base + 8 * (W * j + lay.off_cin) for j in range(N)]
        p_cout = [base + 8 * (W * j + lay.off_cout) for j in range(N)]
        VR = ctypes.c_uint
        keep = [(VR * n_pout)(*P.vrs(lay.plant_out)), (VR * 8)(*C.vrs(CTRL_IN)), (VR * 4)(*C.vrs(CTRL_OUT)),
                (VR * 2)(*P.vrs(PLANT_IN))]
        v_pout, v_cin, v_cout, v_pin = (ctypes.addressof(a) for a in keep)
        pget, pset, pstep = raw_functions(P)
        cget, cset, cstep = raw_functions(C)
        pc, cc = P.component_address(), C.component_address()
        jacobi = self.jacobi
        u_prev = (ctypes.c_double * 2)()   # Jacobi: the u_P held for the plant over the next step
        a_uprev = ctypes.addressof(u_prev)

        def block(steps: int, m: int, tl: list[float]) -> Failure | None:
            _ = (keep, u_prev)  # the value-reference arrays and u_prev live as long as this function
            for j in range(steps):
                st = pget(pc, v_pout, n_pout, p_pout[j])
                if st > 1:
                    return Failure(j, 0, st)
                if jacobi:  # libcosim's scheme: u_P of the controller's state at t_k, inputs of t_(k-1)
                    st = cget(cc, v_cout, 2, a_uprev)
                    if st > 1:
                        return Failure(j, 2, st)
                    st = pset(pc, v_pin, 2, a_uprev)
                    if st > 1:
                        return Failure(j, 3, st)
                st = cset(cc, v_cin, 8, p_cin[j])
                if st > 1:
                    return Failure(j, 1, st)
                st = cget(cc, v_cout, 4, p_cout[j])
                if st > 1:
                    return Failure(j, 2, st)
                if not jacobi:
                    st = pset(pc, v_pin, 2, p_cout[j])
                    if st > 1:
                        return Failure(j, 3, st)
                t = tl[j]
                st = cstep(cc, t, h, 1)
                if st > 1:
                    return Failure(j, 4, st)
                st = pstep(pc, t, h, 1)
                if st > 1:
                    return Failure(j, 5, st)
            if steps < m:  # the final point t_n = T: outputs and u_P(T), no step
                j = m - 1
                st = pget(pc, v_pout, n_pout, p_pout[j])
                if st > 1:
                    return Failure(j, 0, st)
                st = cset(cc, v_cin, 8, p_cin[j])
                if st > 1:
                    return Failure(j, 1, st)
                st = cget(cc, v_cout, 4, p_cout[j])
                if st > 1:
                    return Failure(j, 2, st)
            return None

        return block


class GaussSeidel(Explicit):
    name = "gauss-seidel"
    description = ("gauss-seidel: plant outputs -> controller inputs -> controller u_P -> plant; "
                   "zero-order hold, t_k = k h (a digital controller sampled at 1/h)")


class Jacobi(Explicit):
    name = "jacobi"
    jacobi = True
    phrase = "Jacobi (plant fed u_P(t_{k-1}))"
    description = "jacobi (libcosim's scheme): the plant gets the controller's u_P one step late; zero-order hold, t_k = k h"



