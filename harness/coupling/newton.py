"""A strong-coupling master: second-order (ramp) coupling solved by Newton with rollback.

The explicit (Gauss-Seidel) master must keep h below h_lim because the controller's -gamma_I I
feedback crosses the interface. This master takes macro steps hundreds of times longer, with
only what FMI 2.0 co-simulation offers (fmi2GetFMUstate / fmi2SetFMUstate, input derivatives;
FMI 3.0: its FMU states, and the derivatives as derivative inputs, the controller's
der_k_q[i], der_k_q_d[i] and the plant's der_k_u_P[i], set before each step:
harness.system.fmu.Fmu.set_input_derivatives):

Per macro step [t, t + H], with both FMUs' states saved at t, the unknown u = u_P(t + H):
  r(u) = u - C(u): give the plant its voltage over the step as a polynomial from u_P(t) to u
  (ramp(): the ramp bent by the step's second difference, input derivatives of orders 1-2 at
  t); step the plant; give the controller q(t) over the step as the cubic Hermite curve through
  q, q_dot at both ends (and q_d likewise from the reference), as input derivatives of orders
  1-3 at t; step the controller; set its inputs to the plant's outputs and the reference at
  t + H and read u_P there (feedthrough): that is C(u). Solve r(u) = 0 by a quasi-Newton
  iteration: the 2x2 Jacobian of the last converged step, Broyden-updated after each iteration;
  by finite differences through rollback (perturbation 1e-3 (1 + |u_j|), 2 evaluations) when
  there is none or an iteration reduced |r| by less than REFRESH. The start: u extrapolated from
  the last three accepted points (predict()). Converged when |r_i| <= NEWTON_TOL (1 + |u_i|) for both components. A rejected or failed
  attempt leaves none of its Jacobians behind (forget_attempt): the step redone is that of a run
  that never tried it. An FMU call failing (status > 1) or a non-finite residual or Newton step
  inside the iteration is a non-convergence; a failing fmi2GetFMUstate / fmi2SetFMUstate stops
  the run.

The coupling is second order: holding u(t + H) over the step (implicit Euler) has a local error
O(H^2); the ramp's is O(H^3) (the trapezoidal rule for the plant's voltage). The plain ramp
would carry the current loop's stiff mode (rate ~1/h_lim, far beyond 1/H) on undamped, its sign
flipped at every step; the bend (DAMPING, ramp()) damps it to at most 0.7 per step for every
step ratio the controller makes and keeps the order (tests/test_newton.py).

Step policy (error control, the default): each attempt over [t, t + H] is the ramp step and,
from the state at t again, one evaluation of the companion (companion_input()): the parabola
through u at the accepted point before t, at t and the ramp step's u(t + H), one order more
than the ramp; its difference to the ramp step's result at t + H on q, q_dot, I_P, u_P (u_P
the companion's after one Newton step with the ramp's Jacobian, consistent()), weighted by
rtol m + atol_x (m the larger of |x(t + H)| and the signal's fading scale, q weighted by
|q_tilde|; atol_x = atol ATOL_SCALE_x), is the error estimate err (max norm): the ramp's local
error, at the cost of one plant and one controller doStep. (The first step, with no point before
it, compares with u(t + H) held, a first-order difference.) err <= 1: accepted, the FMUs go to
the ramp step's end (a third pair of FMU states), one row; else both go back to t (rollback) and
the attempt is redone shorter. Either way the next H is H SAFETY / err^(1/3) (the local error of
the ramp coupling grows like H^3), within [FAC_MIN, FAC_MAX] times H (at most 1 right after a
rejection) and at most h_max, a safety cap (step.newton_max_factor h_lim, step.newton_max_h) no
accuracy depends on. FAC_MAX is 1.5, not 2: a step that doubles excites the stiff mode more
than the bend damps at that ratio (measured at beta = 10, case stated: u_P 0.98 % off the
monolithic solution with 2, 0.10 % with 1.5, at about the same cost). A step whose Newton
iteration does not converge in MAX_ITER iterations is rolled back and halved, at most
MAX_HALVINGS times in a row. After RESTART_AFTER error-test failures in a row the attempt
restarts: u(t + H) held (implicit Euler, which damps the current loop's stiff mode at once) over
at most RESTART_H h_lim, accepted without the error test (a stiff residual left by an earlier
step looks to the estimate like an error that no step longer than ~h_lim shrinks: measured, 2 of
2,000 campaign runs at beta = 10 stopped there); more than MAX_REJECTIONS error-test failures in
a row stop the run with a clear error. Fixed steps (step.h): every macro step h from the first one on, the same
coupling, halved on non-convergence and doubled back, no error control.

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
trajectory's own (Python) point(), once per attempt at its end time (Reference).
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
from harness.system.errors import InputError, RunError
from harness.system.fmu import FMICallException, Fmu
from harness.system.layout import CTRL_IN, CTRL_OUT, PLANT_IN, PLANT_OUT
from harness.system.pair import Coupled
from harness.system.plan import CasePlan

NEWTON_TOL = 1e-5
MAX_ITER = 8
MAX_HALVINGS = 12
FD_REL = 1e-3
REFRESH = 0.25      # the Jacobian is refreshed when an iteration reduced the residual by less than this
EXPONENTIAL_IN_C = True  # the C kernel computes an exponential reference itself (False: through ref_eval)
REF_CAP = 4         # entries of the reference table (the ends of one attempt: at most 2 are used)
ROWS_BLOCK = 4096   # macro steps per call of the C kernel (rows buffer, progress)

# Error control (embedded estimate): the signals whose local error is estimated, in this order
SIGNALS = ("q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]", "u_P[1]", "u_P[2]")
RTOL = 1e-3           # default relative tolerance (step.rtol, --rtol)
ATOL = 1e-6           # default absolute tolerance (step.atol, --atol), times ATOL_SCALE per signal
EXPONENT = 1.0 / 3.0  # the step law's: the ramp coupling's local error grows like H^3
DAMPING = 1.0 / 4.0   # the ramp's bend (ramp())
# After this many rejections in a row the attempt restarts: u(t + H) held over a step of at most
# RESTART_H h_lim (implicit Euler, which damps the current loop's stiff mode at once), accepted
# without the error test. The ramp's error estimate sees a stiff residual left by an earlier
# step as an error that no step longer than the loop's time constant (~h_lim) shrinks.
RESTART_AFTER = 30
# The step after an accepted one ending at t is at most LOG_STEP t: at least ln 10 / ln 1.25 = 10
# rows per decade of time, so the figures' log time axes draw the first milliseconds' transients
# as curves (the error control alone lets the step grow by FAC_MAX per step there: 5.7 per
# decade, corners in the plot); it binds only early, where the steps are short and cheap.
LOG_STEP = 0.25
RESTART_H = 10.0
# per-signal absolute scales: rad for q (weighted by |q_tilde|, not |q|), rad/s, A, V
ATOL_SCALE = (1e-3, 1e-3, 1e-1, 1e-1, 1.0, 1.0, 10.0, 10.0)
SAFETY = 0.9          # the controller's safety factor
FAC_MIN = 0.2         # the step shrinks at most by this factor at a time
FAC_MAX = 1.5         # and grows at most by this one (1 right after a rejection)
MAX_REJECTIONS = 40   # error-test failures in a row before the run stops
MAX_FACTOR = 1e6      # default safety caps of the macro step (step.newton_max_factor h_lim,
MAX_H = 0.05          # step.newton_max_h s): no accuracy depends on them
INTERIOR = tuple(k / 9.0 for k in range(1, 9))  # where the peak of ||q_tilde|| is also looked for

Ref = tuple[float, float, float, float]  # q_d[1], q_d[2], q_d_dot[1], q_d_dot[2]
# the controller's input derivatives: orders 1-3 of q[1], q[2], q_d[1], q_d[2]
DER_INPUTS = tuple(n for n in ("q[1]", "q[2]", "q_d[1]", "q_d[2]") for _ in range(3))
DER_ORDERS = (1, 2, 3) * 4
# the plant's input derivatives: orders 1 and 2 of u_P[1], u_P[2] (the ramp sets order 2 to zero)
PLANT_DER_INPUTS = ("u_P[1]", "u_P[2]", "u_P[1]", "u_P[2]")
PLANT_DER_ORDERS = (1, 1, 2, 2)


def derivative_vrs(controller: Fmu) -> list[int]:
    """The value references the controller's input derivatives DER_INPUTS, DER_ORDERS are set on
    (Fmu.input_derivative_vrs; FMI 3.0: its derivative inputs); InputError when it has none."""
    try:
        return controller.input_derivative_vrs(DER_INPUTS, DER_ORDERS)
    except KeyError as exc:
        raise InputError(f"{controller.path}: the Newton master needs the controller's input derivatives: "
                         f"{exc.args[0]}") from None


def plant_derivative_vrs(plant: Fmu) -> list[int]:
    """The value references the plant's input derivatives PLANT_DER_INPUTS, PLANT_DER_ORDERS are
    set on; InputError when the plant cannot take its voltage as a polynomial (FMI 2.0:
    canInterpolateInputs="false"; FMI 3.0: no der_1_u_P[i], der_2_u_P[i] inputs)."""
    need = f"{plant.path}: the Newton master gives the plant's u_P as a ramp over each macro step"
    if plant.fmi == 2 and not getattr(plant.model_description.coSimulation, "canInterpolateInputs", False):
        raise InputError(f"{need}: the plant has canInterpolateInputs=\"false\"")
    try:
        return plant.input_derivative_vrs(PLANT_DER_INPUTS, PLANT_DER_ORDERS)
    except KeyError as exc:
        raise InputError(f"{need}: {exc.args[0]}") from None


def ramp(t: float, u_t, u1, H: float, prev) -> tuple[float, float, float, float]:  # noqa: ANN001
    """The plant's input derivatives (orders 1, 1, 2, 2) of its voltage over [t, t + H] (the
    kernel's ramp(), operation for operation): from u_t at t to u1 at t + H, the ramp
    u_t + (u1 - u_t) x bent by kappa x (1 - x) (x = s / H), kappa = 6 DAMPING H (D1 - D0) with D1
    the step's slope and D0 that of the accepted step before (no bend before there is one).

    Why the bend: the plain ramp is the trapezoidal rule for the current loop that the
    controller's -gamma_I I closes through the interface; its stiff mode (rate ~1/h_lim, far
    beyond 1/H) comes out of each macro step multiplied by -1, undamped, and the error estimate
    then sees it at every step. The bend adds DAMPING H (D1 - D0) (a second difference: O(H^2)
    for a smooth u) to the step's mean of u, which keeps the coupling second order and, in the
    stiff limit, gives the mode the amplification of the roots of
    (1/2 + c) z^2 + (1/2 - c (1 + w)) z + c w = 0 (c = DAMPING, w = H / H_before): |z| <= 0.6
    for every step ratio w up to FAC_MAX."""
    if prev is None:
        return (u1[0] - u_t[0]) / H, (u1[1] - u_t[1]) / H, 0.0, 0.0
    tp, up = prev
    hp = t - tp
    d = [0.0, 0.0, 0.0, 0.0]
    for i in range(2):
        D1 = (u1[i] - u_t[i]) / H
        D0 = (u_t[i] - up[i]) / hp
        kappa = 6.0 * DAMPING * H * (D1 - D0)
        d[i] = D1 + kappa / H
        d[2 + i] = -2.0 * kappa / (H * H)
    return d[0], d[1], d[2], d[3]


def predict(t: float, H: float, u, prev, prev2):  # noqa: ANN001, ANN201
    """Newton's start for u(t + H) (the kernel's predict(), operation for operation): the parabola
    through the last three accepted points (prev2, prev, (t, u)), else the line through the last
    two, else u. The line's error, O(H^2), took a second correction in most steps; the
    parabola's is O(H^3) (measured on the paper's cases: 5-10 % fewer plant doSteps)."""
    g = [u[0], u[1]]
    for i in range(2):
        if prev2 is not None:
            tp, up = prev
            tq, uq = prev2
            D1 = (u[i] - up[i]) / (t - tp)
            D0 = (up[i] - uq[i]) / (tp - tq)
            b = (D1 - D0) / (t - tq)
            g[i] = u[i] + H * (D1 + b * (H + (t - tp)))
        elif prev is not None:
            tp, up = prev
            g[i] = u[i] + H * ((u[i] - up[i]) / (t - tp))
    return (g[0], g[1])


def companion_input(t: float, u_t, u1, H: float, prev):  # noqa: ANN001, ANN201
    """The plant's voltage of the error estimate's companion over [t, t + H] (the kernel's
    companion_input(), operation for operation): (its value at t, derivatives orders 1, 1, 2, 2).
    With the accepted point (t_p, u_p) before t: the parabola through u_p, u_t and the ramp
    step's u1 at t_p, t, t + H, of one order more than the ramp, so the difference of the two
    results is the ramp's own local error (O(H^3)); before there is one (the first step): u1 held, the first-order coupling (an O(H^2)
    difference: a cautious start)."""
    if prev is None:
        return (u1[0], u1[1]), (0.0, 0.0, 0.0, 0.0)
    tp, up = prev
    hp = t - tp
    d1, d2 = [0.0, 0.0], [0.0, 0.0]
    for i in range(2):
        D1 = (u1[i] - u_t[i]) / H
        D0 = (u_t[i] - up[i]) / hp
        b = (D1 - D0) / (H + hp)
        d1[i] = D1 - b * H
        d2[i] = 2.0 * b
    return (u_t[0], u_t[1]), (d1[0], d1[1], d2[0], d2[1])


def consistent(J, u1, out_c):  # noqa: ANN001, ANN201
    """The companion's controller outputs with u_P replaced by its consistent value, one Newton
    step of u = C_c(u) from u1 with the ramp step's Jacobian J of r (the kernel's consistent(),
    operation for operation): the companion reads u_P = C_c(u1) with the plant driven to u1, and the
    electrical loop's gain turns the small current difference into a large u_P difference that
    the closed loop would not have. Unchanged without a usable Jacobian."""
    if J is None:
        return out_c
    r0, r1 = u1[0] - out_c[0], u1[1] - out_c[1]
    det = J[0][0] * J[1][1] - J[0][1] * J[1][0]
    if det == 0.0:
        return out_c
    st0 = (J[1][1] * r0 - J[0][1] * r1) / det
    st1 = (J[0][0] * r1 - J[1][0] * r0) / det
    if not (math.isfinite(st0) and math.isfinite(st1)):
        return out_c
    return [u1[0] - st0, u1[1] - st1, out_c[2], out_c[3]]


@dataclass
class Counts:
    plant_steps: int = 0
    controller_steps: int = 0
    rollbacks: int = 0
    newton_iterations: int = 0
    macro_steps: int = 0
    halvings: int = 0
    rejections: int = 0   # attempts rolled back because their error estimate was above the tolerance
    restarts: int = 0     # attempts that restarted from u(t + H) held (RESTART_AFTER)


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


class Reference:
    """q_d, q_d_dot at the end of an attempted step, from the trajectory's point(): the step
    sizes come from the error controller, so the times are not known in advance; each attempt
    writes its time t + H into the table and evaluates it in one call. The C kernel writes the same times into the same table and
    calls evaluate() through a callback: the same values, bitwise. (One call per attempt: the
    table is read and written through a ctypes view, the values come from point(), not from
    numpy's evaluate(), whose overhead on two values was half of a Newton run.)"""

    def __init__(self, traj, cap: int | None = None) -> None:  # noqa: ANN001
        self.traj = traj
        self.table = np.zeros((max(2, cap or REF_CAP), 5))   # t, q_d[1], q_d[2], q_d_dot[1], q_d_dot[2]
        self._cells = (ctypes.c_double * self.table.size).from_buffer(self.table)

    def evaluate(self, n: int) -> None:
        """q_d, q_d_dot at the first n times of the table."""
        cells, point = self._cells, self.traj.point
        for i in range(0, 5 * n, 5):
            cells[i + 1], cells[i + 2], cells[i + 3], cells[i + 4] = point(cells[i])

    def entry(self, i: int) -> Ref:
        c, k = self._cells, 5 * i
        return c[k + 1], c[k + 2], c[k + 3], c[k + 4]

    def at(self, t1: float) -> Ref:
        """q_d, q_d_dot at t1 (the kernel's ref_at())."""
        self._cells[0] = t1
        self.evaluate(1)
        return self.entry(0)


class FmuState:
    """One reusable FMU-state buffer of an FMU (fmi2GetFMUstate / fmi3GetFMUState overwrites it in place)."""

    def __init__(self, fmu: Fmu) -> None:
        self.fmu = fmu
        self.ptr = ctypes.c_void_p()

    def save(self) -> None:
        if not self.fmu.save_state(self.ptr):
            raise RunError(f"{self.fmu.path.name}: {self.fmu.function_name('get_state')} failed")

    def restore(self) -> None:
        if not self.fmu.restore_state(self.ptr):
            raise RunError(f"{self.fmu.path.name}: {self.fmu.function_name('set_state')} failed")

    def free(self) -> None:
        self.fmu.free_state(self.ptr)


class NewtonMaster:
    """The Python reference loop's pieces (run() strings them together)."""

    def __init__(self, cp: Coupled, traj) -> None:  # noqa: ANN001
        self.P, self.C = cp.plant, cp.controller
        self.traj = traj
        self.ref = Reference(traj)
        self.counts = Counts()
        self.sP, self.sC = FmuState(self.P), FmuState(self.C)     # at the start of a macro step
        self.eP, self.eC = FmuState(self.P), FmuState(self.C)     # at the end of an attempt's ramp step
        self.p_out = self.P.vrs(PLANT_OUT)            # q_dot, q, I_P
        self.p_u = self.P.vrs(PLANT_IN)
        self.c_in = self.C.vrs(CTRL_IN)        # q, I_P, q_d, q_d_dot
        self.c_out = self.C.vrs(CTRL_OUT)
        self.c_der_names, self.c_der_order = list(DER_INPUTS), list(DER_ORDERS)
        self.c_der_vr = derivative_vrs(self.C)   # FMI 3.0: the derivative inputs' value references
        self.p_der_names, self.p_der_order = list(PLANT_DER_INPUTS), list(PLANT_DER_ORDERS)
        self.p_der_vr = plant_derivative_vrs(self.P)
        self.jac: list[list[list[float]] | None] = [None, None]   # the last converged Jacobian (kind 0)
        self.jac_attempt = list(self.jac)                         # at the start of the current attempt
        self.prev: tuple[float, tuple[float, float]] | None = None   # (t, u) accepted before the current t
        self.prev2: tuple[float, tuple[float, float]] | None = None  # and the one before it
        self.restart = False   # the attempt is a restart (RESTART_AFTER)
        self.restart_h = RESTART_H * h_limit(cp.L, cp.R, cp.gamma_I)


    # -- one evaluation of C(u) over [t, t + H] from the saved states
    def plant_outputs(self) -> list[float]:
        return self.P.get_real(self.p_out)

    def evaluate(self, t: float, H: float, pu, pd, y0, ref0: Ref, ref1: Ref, rollback: bool):  # noqa: ANN001, ANN201
        """(u_P of the controller, its outputs, the plant's outputs y(t + H)) with the plant's
        voltage pu + pd[0:2] s + pd[2:4] s^2 / 2 over the step (PLANT_DER_INPUTS)."""
        if rollback:
            self.sP.restore()
            self.sC.restore()
            self.counts.rollbacks += 1
        self.P.set_real(self.p_u, [pu[0], pu[1]])
        self.P.set_input_derivatives(self.p_der_names, self.p_der_order, [pd[0], pd[1], pd[2], pd[3]])
        self.P.do_step(t, H, False)
        self.counts.plant_steps += 1
        y1 = self.P.get_real(self.p_out)
        der = [*hermite(y0[2], y0[0], y1[2], y1[0], H), *hermite(y0[3], y0[1], y1[3], y1[1], H),
               *hermite(ref0[0], ref0[2], ref1[0], ref1[2], H), *hermite(ref0[1], ref0[3], ref1[1], ref1[3], H)]
        self.C.set_input_derivatives(self.c_der_names, self.c_der_order, der)
        self.C.do_step(t, H, False)
        self.counts.controller_steps += 1
        self.C.set_real(self.c_in, [y1[2], y1[3], y1[4], y1[5], *ref1])
        out = self.C.get_real(self.c_out)
        return out[:2], out, y1

    def plant_input(self, t: float, u_t, u1, H: float):  # noqa: ANN001, ANN201
        """The plant's voltage over [t, t + H] for the iterate u1 (the kernel's plant_input()):
        the bent ramp from u_t (ramp()), or u1 held in a restart (RESTART_AFTER)."""
        if self.restart:
            return (u1[0], u1[1]), (0.0, 0.0, 0.0, 0.0)
        return (u_t[0], u_t[1]), ramp(t, u_t, u1, H, self.prev)

    def macro_step(self, t: float, H: float, u, u_t, y0, ref0: Ref | None = None,  # noqa: ANN001, ANN201
                   ref1: Ref | None = None, kind: int = 0):
        """Newton on r(u) = u - C(u) for u = u_P(t + H) from the guess u, the plant's voltage the
        ramp from u_t = u_P(t) to u; returns (u, controller outputs, y(t+H)) or None, and then both
        FMUs are back at t (ref0, ref1: q_d, q_d_dot at t and t + H; default: from the trajectory).
        The iteration starts from the last converged Jacobian of its kind (0; the C kernel's
        table has room for two), Broyden-updated, refreshed by finite differences when there is
        none or the residual fell by less than REFRESH (the kernel's macro_step())."""
        if ref0 is None:
            ref0 = self.traj.point(t)
        if ref1 is None:
            ref1 = self.traj.point(t + H)
        self.sP.save()
        self.sC.save()
        u0, u1 = float(u[0]), float(u[1])
        J = self.jac[kind]
        valid = J is not None
        J = [list(J[0]), list(J[1])] if valid else [[0.0, 0.0], [0.0, 0.0]]
        rollback, have_step, r_prev, s0, s1 = False, False, -1.0, 0.0, 0.0
        for _ in range(MAX_ITER):
            self.counts.newton_iterations += 1
            try:  # an FMU refusing a wild iterate is a non-convergence: roll back and halve
                uc, out, y1 = self.evaluate(t, H, *self.plant_input(t, u_t, (u0, u1), H), y0, ref0, ref1,
                                            rollback)
                rollback = True
                r0, r1 = u0 - uc[0], u1 - uc[1]
                if not (math.isfinite(r0) and math.isfinite(r1)):
                    break
                rn = _norm2(r0, r1)
                # each component to its own size: with the norm of both, a large u_P[1] let u_P[2]
                # keep a residual above its error tolerance, which no shorter step removes
                if abs(r0) <= NEWTON_TOL * (1.0 + abs(u0)) and abs(r1) <= NEWTON_TOL * (1.0 + abs(u1)):
                    self.jac[kind] = J if valid else None
                    return (u0, u1), out, y1
                if valid and have_step and s0 * s0 + s1 * s1 > 0.0:   # Broyden: J += r s^T / (s^T s), s the last step
                    ss = s0 * s0 + s1 * s1
                    J = [[J[0][0] + r0 * s0 / ss, J[0][1] + r0 * s1 / ss],
                         [J[1][0] + r1 * s0 / ss, J[1][1] + r1 * s1 / ss]]
                if not valid or (r_prev >= 0.0 and rn > REFRESH * r_prev):
                    for j in range(2):
                        up = [u0, u1]
                        du = FD_REL * (1.0 + abs(up[j]))
                        up[j] = up[j] + du
                        ucp, _, _ = self.evaluate(t, H, *self.plant_input(t, u_t, up, H), y0, ref0, ref1, True)
                        J[0][j] = ((up[0] - ucp[0]) - r0) / du
                        J[1][j] = ((up[1] - ucp[1]) - r1) / du
                    valid = True
                r_prev = rn
            except FMICallException:
                break
            det = J[0][0] * J[1][1] - J[0][1] * J[1][0]
            if det == 0.0:
                break
            st0 = (J[1][1] * r0 - J[0][1] * r1) / det
            st1 = (J[0][0] * r1 - J[1][0] * r0) / det
            if not (math.isfinite(st0) and math.isfinite(st1)):
                break
            s0, s1, have_step = -st0, -st1, True
            u0, u1 = u0 - st0, u1 - st1
        self.jac[kind] = None
        self.sP.restore()
        self.sC.restore()
        self.counts.rollbacks += 1
        return None

    def attempt(self, t: float, H: float, u, y0, M: tuple[float, ...], ref0: Ref,  # noqa: ANN001, ANN201
                tol: Tolerance):
        """One error-controlled attempt over [t, t + H] (the kernel's attempt()): the ramp step,
        solved by Newton from u extrapolated from the accepted points before t (predict()); then, from the state
        at t again, the companion (companion_input: one evaluation, no iteration) whose difference
        to the ramp's result at t + H is the error estimate err (error_norm, the signals' scales M
        at t). Returns None when the Newton iteration did not converge (both FMUs back at t), else
        (err, (t + H, u, controller outputs, y, ref at t + H)) with the FMUs at the end of the
        companion: accept_attempt() brings them to the ramp's end, restore_attempt() back to t."""
        t1 = t + H
        ref1 = self.ref.at(t1)
        self.jac_attempt = list(self.jac)
        res = self.macro_step(t, H, predict(t, H, u, self.prev, self.prev2), u, y0, ref0, ref1, 0)
        if res is None:
            self.forget_attempt()
            return None
        u1, out1, y1 = res
        self.eP.save()
        self.eC.save()
        if self.restart:   # no error test (restart_after)
            return 0.0, (t1, u1, out1, y1, ref1)
        self.sP.restore()
        self.sC.restore()
        self.counts.rollbacks += 1
        pu, pd = companion_input(t, u, u1, H, self.prev)
        try:
            _, out_c, y_c = self.evaluate(t, H, pu, pd, y0, ref0, ref1, False)
            err = error_norm(y_c, consistent(self.jac[0], u1, out_c), y1, out1, ref1, M, tol)
        except FMICallException:   # the companion refused: no estimate, the step is too long
            err = math.inf
        return err, (t1, u1, out1, y1, ref1)

    def accept_attempt(self) -> None:
        """Both FMUs to the end of the ramp step of the last attempt."""
        self.eP.restore()
        self.eC.restore()
        self.counts.rollbacks += 1

    def forget_attempt(self) -> None:
        """The Jacobians back to the start of the last attempt (the kernel's forget_attempt()): a
        rejected or failed attempt leaves none of its own behind, so the step redone is that of
        a run that never tried it."""
        self.jac = list(self.jac_attempt)

    def restore_attempt(self) -> None:
        """Both FMUs back to the start of the last attempt."""
        self.sP.restore()
        self.sC.restore()
        self.counts.rollbacks += 1

    def free(self) -> None:
        for s in (self.sP, self.sC, self.eP, self.eC):
            s.free()


@dataclass(frozen=True)
class Tolerance:
    """rtol and the absolute tolerance of each of SIGNALS (atol times ATOL_SCALE)."""
    rtol: float
    atol: tuple[float, ...]

    @staticmethod
    def of(rtol: float, atol: float) -> "Tolerance":
        return Tolerance(float(rtol), tuple(float(atol) * s for s in ATOL_SCALE))


def magnitudes(y, out, ref: Ref) -> tuple[float, ...]:  # noqa: ANN001
    """|x| of each of SIGNALS (q as |q_tilde|: the error of q is that of q_tilde, and its scale is
    the tracking error, not the angle)."""
    return (abs(y[2] - ref[0]), abs(y[3] - ref[1]), abs(y[0]), abs(y[1]), abs(y[4]), abs(y[5]),
            abs(out[0]), abs(out[1]))


def fade(M: tuple[float, ...], y1, out1, ref1: Ref, t0: float, t1: float) -> tuple[float, ...]:  # noqa: ANN001
    """The signals' scales after an accepted step [t0, t1] (the kernel's fade()): the larger of
    |x(t1)| and the scale at t0 times (t0/t1)^2. So the scale is the largest |x(s)| (s/t)^2 of
    the past: a peak fades by 100 per decade of time. A signal passing through zero is held to
    rtol of its size on that time scale (about a tenth of its slope times t), not to rtol of its
    instantaneous value (which would ask for ever shorter steps towards the crossing); a
    signal that decays faster than t^-2 after a transient still gets its own size within a
    decade."""
    f = t0 / t1
    f = f * f
    m = magnitudes(y1, out1, ref1)
    out = []
    for i in range(8):
        d = M[i] * f
        out.append(d if d > m[i] else m[i])
    return tuple(out)


def error_norm(y_big, out_big, y1, out1, ref1: Ref, M: tuple[float, ...], tol: Tolerance) -> float:  # noqa: ANN001
    """The weighted max norm of the difference of two results at the end of a step (the kernel's
    error_norm(), operation for operation): max over SIGNALS of |x1 - x_big| / (rtol m + atol_x),
    m the larger of |x1| and the signal's scale M at the start of the step (fade()). NaN when a
    value is not finite."""
    big = (y_big[2], y_big[3], y_big[0], y_big[1], y_big[4], y_big[5], out_big[0], out_big[1])
    end = (y1[2], y1[3], y1[0], y1[1], y1[4], y1[5], out1[0], out1[1])
    m1 = magnitudes(y1, out1, ref1)
    e = 0.0
    for i in range(8):
        m = M[i] if M[i] > m1[i] else m1[i]
        r = abs(end[i] - big[i]) / (tol.rtol * m + tol.atol[i])
        if not (r <= e):   # NaN propagates
            e = r
    return e


class StepControl:
    """The step-size controller of the error-controlled loop (the kernel's control(), operation
    for operation): an attempt is accepted when err <= 1; the next step is H times
    SAFETY / err^EXPONENT (the local error of the ramp coupling grows like H^3), clipped to
    [FAC_MIN, FAC_MAX] (at most 1 right after a rejection), and to h_max."""

    def __init__(self, h_max: float) -> None:
        self.h_max = h_max
        self.rejected_last = False
        self.rejections_in_a_row = 0

    def propose(self, H: float, err: float) -> tuple[bool, float]:
        """(accepted, the next step) after an attempt of H with error estimate err."""
        f = FAC_MAX if err == 0.0 else SAFETY / math.pow(err, EXPONENT)
        if not (f >= FAC_MIN):    # NaN too
            f = FAC_MIN
        accepted = err <= 1.0
        if f > FAC_MAX:
            f = FAC_MAX
        if accepted and self.rejected_last and f > 1.0:
            f = 1.0
        H_next = H * f
        if H_next > self.h_max:
            H_next = self.h_max
        self.rejected_last = not accepted
        self.rejections_in_a_row = 0 if accepted else self.rejections_in_a_row + 1
        return accepted, H_next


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


def _too_many_rejections(t: float, Hs: float) -> RunError:
    return RunError(f"Newton master: the error test failed {MAX_REJECTIONS} times in a row at t = {t:.9g} s "
                    f"(last macro step {Hs:.3g} s): the tolerance cannot be met")


def _run_python(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
                ref: Ref, feed: _Feed, tol: Tolerance | None,
                force_reject: int = -1) -> tuple[tuple[float, float], Counts]:
    """tol None: fixed steps (no error control); force_reject: the attempt (0, 1, ...) whose
    error estimate is taken as infinite (a test's seam; the kernel's force_reject)."""
    pending: list[list[float]] = []
    peak = (0.0, 0.0)
    u = (out[0], out[1])
    t, H, halvings = 0.0, h_first, 0
    ctl = StepControl(h_max)
    attempts = 0
    M = magnitudes(y, out, ref)
    t_stop = T * (1.0 - 1e-14)

    def accept(t0: float, Hs: float, y0, ref0: Ref, t1: float, u1, out1, y1, ref1: Ref) -> None:  # noqa: ANN001
        nonlocal peak
        n, tn = interior_peak(y0, y1, ref0, ref1, t0, Hs)
        if n > peak[0] or (n == peak[0] and tn > peak[1]):
            peak = (n, tn)
        nm.counts.macro_steps += 1
        row = _row(t1, ref1, y1, out1)
        pending.append(row)
        if not all(math.isfinite(v) for v in row):
            feed.failed(np.array(pending))
            raise _non_finite(t1)

    while t < t_stop:
        if len(pending) >= ROWS_BLOCK:
            feed.rows(np.array(pending), final=False)
            pending = []
        Hs = min(H, T - t)
        if tol is None:
            ref1 = nm.ref.at(t + Hs)
            res = nm.macro_step(t, Hs, u, u, y, ref, ref1)
        else:
            nm.restart = ctl.rejections_in_a_row >= RESTART_AFTER
            if nm.restart:
                Hs = min(Hs, nm.restart_h)
                nm.counts.restarts += 1
            res = nm.attempt(t, Hs, u, y, M, ref, tol)
        if res is None:
            halvings += 1
            nm.counts.halvings += 1
            if halvings > MAX_HALVINGS:
                raise _no_convergence(t, Hs)
            H = Hs / 2.0
            continue
        halvings = 0
        if tol is None:
            u1, out1, y1 = res
            accept(t, Hs, y, ref, t + Hs, u1, out1, y1, ref1)
            nm.prev = (t, u)
            t, u, out, y, ref = t + Hs, u1, out1, y1, ref1
            H = min(2.0 * Hs, h_max)
            continue
        err, b = res
        if attempts == force_reject:
            err = math.inf
        attempts += 1
        ok, H = ctl.propose(Hs, err)
        if not ok:
            nm.restore_attempt()
            nm.forget_attempt()
            nm.counts.rejections += 1
            if ctl.rejections_in_a_row >= MAX_REJECTIONS:
                raise _too_many_rejections(t, Hs)
            continue
        nm.accept_attempt()
        t1, u1, out1, y1, ref1 = b
        if H > LOG_STEP * t1:   # rows dense enough on a log time axis
            H = LOG_STEP * t1
        accept(t, t1 - t, y, ref, t1, u1, out1, y1, ref1)
        M = fade(M, y1, out1, ref1, t, t1)
        nm.prev2, nm.prev = nm.prev, (t, u)
        t, u, out, y, ref = t1, u1, out1, y1, ref1
    feed.rows(np.array(pending).reshape(-1, nk.COLS), final=True)
    return peak, nm.counts


def _run_c(nm: NewtonMaster, T: float, h_first: float, h_max: float, y: list[float], out: list[float],
           ref: Ref, feed: _Feed, tol: Tolerance | None,
           force_reject: int = -1) -> tuple[tuple[float, float], Counts]:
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
           "vr_cder": nm.c_der_vr, "der_order": nm.c_der_order, "vr_pder": nm.p_der_vr,
           "pder_order": nm.p_der_order}
    control = None if tol is None else {
        "rtol": tol.rtol, "atol": list(tol.atol), "safety": SAFETY, "fac_min": FAC_MIN, "fac_max": FAC_MAX,
        "max_rejections": MAX_REJECTIONS, "force_reject": force_reject, "exponent": EXPONENT,
        "restart_after": RESTART_AFTER, "restart_h": nm.restart_h, "log_step": LOG_STEP}
    closed = getattr(nm.ref.traj, "closed_form", None)
    k = nk.Kernel(nm.P, nm.C, vrs, T, h_max, NEWTON_TOL, FD_REL, MAX_ITER, MAX_HALVINGS, nm.ref.table, cb,
                  control, REFRESH, exponential=closed() if closed is not None and EXPONENTIAL_IN_C else None,
                  damping=DAMPING)
    st = k.st
    st.t, st.H = 0.0, h_first
    st.u[:] = out[:2]
    st.y[:] = y
    st.out[:] = out
    st.ref[:] = ref
    st.scale[:] = magnitudes(y, out, ref)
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
            if status == nk.NW_TOO_MANY_REJECTIONS:
                raise _too_many_rejections(st.err_t, st.err_H)
            if status == nk.NW_NON_FINITE:
                feed.rows(pending, final=False)
                feed.failed(buf[:n].copy())
                raise _non_finite(st.err_t)
            if status == nk.NW_STATE_FAILED:
                fmu = (nm.P, nm.C)[st.err_fmu]
                raise RunError(f"{fmu.path.name}: {fmu.function_name(('get_state', 'set_state')[st.err_call])} failed")
            if status == nk.NW_REF_FAILED and failures:
                raise failures[0]
            raise RunError(f"Newton kernel: unexpected status {status}")
    finally:
        k.release()
        del cb
    feed.rows(pending, final=True)
    counts = Counts(plant_steps=st.plant_steps, controller_steps=st.controller_steps, rollbacks=st.rollbacks,
                    newton_iterations=st.newton_iterations, macro_steps=st.macro_steps,
                    halvings=st.halvings_total, rejections=st.rejections, restarts=st.restarts)
    return (st.peak, st.t_peak), counts


def _row(t: float, ref: Ref, y, out) -> list[float]:  # noqa: ANN001
    """One row of layout.COLUMNS (the kernel writes the same)."""
    return [t, ref[0], ref[1], ref[2], ref[3], y[2], y[3], y[0], y[1], y[4], y[5], out[0], out[1], out[2],
            out[3], _norm2(y[2] - ref[0], y[3] - ref[1])]


class Newton(Scheme):
    """The strong-coupling scheme (this module's docstring)."""

    name = "newton"
    fixed_steps = False
    description = ("newton: implicit coupling solved by Newton with rollback, the plant's voltage a ramp and "
                   "the controller's inputs cubic Hermite curves over each macro step (approximates the "
                   "continuous-time closed loop)")

    def limit(self, cp: Coupled) -> float:
        """No stability limit of its own: the explicit h_lim is the unit of its macro steps."""
        return h_limit(cp.L, cp.R, cp.gamma_I)

    def plan(self, plan: CasePlan, cp: Coupled) -> None:
        derivative_vrs(cp.controller)   # refused here, before any run, when the controller has none
        plant_derivative_vrs(cp.plant)  # or the plant
        plan.h_lim = self.limit(cp)
        max_factor = float(plan.step.get("newton_max_factor", MAX_FACTOR))
        max_h = plan.step.get("newton_max_h", MAX_H)
        rtol = float(plan.step.get("rtol") or RTOL)
        atol = float(plan.step.get("atol") or ATOL)
        if plan.h_requested is not None:
            # a fixed macro step: the first step too (halved on non-convergence, then doubled back)
            plan.h = min(plan.h_requested, plan.T)
            plan.options = {"fixed": True, "h_first": plan.h}
            plan.n_steps = max(1, math.ceil(plan.T / plan.h))
            plan.step_note = (f"Newton, fixed macro step h = {plan.h:.6g} s = {plan.h / plan.h_lim:.4g} h_lim "
                              f"(halved where Newton does not converge; no error control)")
        else:  # error-controlled macro steps from h_lim, at most the safety cap
            cap = math.inf if max_h is None else float(max_h)
            plan.h = min(max_factor * plan.h_lim, cap, plan.T)
            plan.options = {"fixed": False, "h_first": min(plan.h_lim, plan.h), "rtol": rtol, "atol": atol}
            plan.n_steps = max(1, math.ceil(plan.T / plan.h))  # at least: the policy starts small
            plan.step_note = (f"Newton, error-controlled macro steps (rtol = {rtol:g}, atol = {atol:g}; "
                              f"ramp coupling, embedded estimate), from h_lim, capped at {plan.h:.3g} s "
                              f"(min({max_factor:g} h_lim, {cap:g} s), a safety limit)")
        plan.stride = 1

    def run(self, cp: Coupled, plan: CasePlan, observers: Observer, force_reject: int = -1) -> dict[str, Any]:
        """Run [0, T]: the rows (one per macro step) through the observers, block by block.
        force_reject: the attempt (0, 1, ...) whose error estimate is taken as infinite (tests)."""
        self.check_loop(plan)
        T, h_max = plan.T, plan.h
        h_first = plan.options.get("h_first", min(plan.h_lim, plan.h))
        fixed = plan.options.get("fixed", False)
        tol = None if fixed else Tolerance.of(plan.options.get("rtol", RTOL), plan.options.get("atol", ATOL))
        traj = plan.make_trajectory()
        nm = NewtonMaster(cp, traj)
        feed = _Feed(observers)
        try:
            y = nm.plant_outputs()
            ref = traj.point(0.0)
            nm.C.set_real(nm.c_in, [y[2], y[3], y[4], y[5], *ref])
            out = nm.C.get_real(nm.c_out)
            feed.rows(np.array([_row(0.0, ref, y, out)]), final=T <= 0.0)
            run = _run_python if plan.loop == "python" else _run_c
            peak, counts = run(nm, T, h_first, h_max, y, out, ref, feed, tol, force_reject)
        finally:
            nm.free()
        observers.peak_inside(*peak)
        tolerance = None if tol is None else {"rtol": tol.rtol, "atol": plan.options.get("atol", ATOL),
                                              "atol_signals": dict(zip(SIGNALS, tol.atol))}
        return {"h": feed.h_longest, "h_first": h_first, "h_max": h_max, "t_end": feed.t_end,
                "n_steps": counts.macro_steps, "counts": counts.__dict__, "tolerance": tolerance}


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
