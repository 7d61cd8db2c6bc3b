"""ctypes binding of the Newton master's C kernel (harness/coupling/kernels/newton.c, newton.h).

The kernel runs all macro steps of a Newton run (harness/coupling/newton.py has the Python reference and
the description): it calls the FMUs' own fmi2GetReal / fmi2SetReal / fmi2DoStep /
fmi2GetFMUstate / fmi2SetFMUstate / fmi2SetRealInputDerivatives (FMI 3.0: fmi3GetFloat64 /
fmi3SetFloat64 / fmi3DoStep / fmi3GetFMUState / fmi3SetFMUState, the input derivatives as
fmi3SetFloat64 of the derivative inputs), the function pointers of the libraries fmpy loaded,
with the components fmpy instantiated. The reference trajectory: the kernel writes the times the
step policy will ask for into a table and calls back (``ref_eval``) for q_d, q_d_dot there,
through the same harness.coupling.newton.Reference code the Python path uses; or, for the
exponential trajectory (``exponential=(a, q_f, d)``), computes them itself with the operations of
ExponentialTrajectory.point (bitwise the same values; a callback per attempt was a tenth of the
kernel's time).

Built and loaded by harness/coupling/kernels/build.py (build/kernel/libnewton.so).
"""
from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

from harness.coupling.kernels.build import load
from harness.system.layout import N_COLUMNS

(NW_DONE, NW_MORE, NW_NO_CONVERGENCE, NW_NON_FINITE, NW_STATE_FAILED, NW_REF_FAILED,
 NW_TOO_MANY_REJECTIONS) = range(7)
COLS = N_COLUMNS  # the kernel's rows: layout.COLUMNS (layout.h)

REF_EVAL = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_longlong)
_V = ctypes.c_void_p


class nw_fmu(ctypes.Structure):
    """newton.h's nw_fmu (the function fields: unions of the FMI 2.0 / 3.0 function pointers)."""
    _fields_ = [("comp", _V), ("get", _V), ("set", _V), ("step", _V), ("get_state", _V), ("set_state", _V),
                ("free_state", _V), ("set_der", _V), ("fmi", ctypes.c_int)]


class nw_config(ctypes.Structure):
    _fields_ = [("plant", nw_fmu), ("ctrl", nw_fmu),
                ("vr_pout", ctypes.c_uint * 6), ("vr_pu", ctypes.c_uint * 2), ("vr_cin", ctypes.c_uint * 8),
                ("vr_cout", ctypes.c_uint * 4), ("vr_cder", ctypes.c_uint * 12), ("der_order", ctypes.c_int * 12),
                ("T", ctypes.c_double), ("h_max", ctypes.c_double), ("tol", ctypes.c_double),
                ("fd_rel", ctypes.c_double), ("max_iter", ctypes.c_int), ("max_halvings", ctypes.c_int),
                ("ref", _V), ("ref_cap", ctypes.c_longlong), ("ref_eval", _V),
                ("controlled", ctypes.c_int), ("rtol", ctypes.c_double), ("atol", ctypes.c_double * 8),
                ("safety", ctypes.c_double), ("fac_min", ctypes.c_double), ("fac_max", ctypes.c_double),
                ("max_rejections", ctypes.c_int), ("force_reject", ctypes.c_longlong), ("refresh", ctypes.c_double),
                ("ref_exp_a", ctypes.c_double), ("ref_exp_qf", ctypes.c_double * 2), ("ref_exp_d", ctypes.c_double * 2),
                ("vr_pder", ctypes.c_uint * 4), ("pder_order", ctypes.c_int * 4), ("exponent", ctypes.c_double),
                ("damping", ctypes.c_double), ("restart_after", ctypes.c_int), ("restart_h", ctypes.c_double),
                ("log_step", ctypes.c_double)]


D, LL = ctypes.c_double, ctypes.c_longlong


class nw_state(ctypes.Structure):
    _fields_ = [("t", D), ("H", D), ("u", D * 2), ("y", D * 6), ("out", D * 4), ("ref", D * 4),
                ("halvings", LL), ("state_plant", _V), ("state_ctrl", _V), ("end_plant", _V),
                ("end_ctrl", _V), ("attempts", LL), ("rejections_in_a_row", LL), ("rejected_last", ctypes.c_int),
                ("scale", D * 8),
                ("plant_steps", LL), ("controller_steps", LL), ("rollbacks", LL), ("newton_iterations", LL),
                ("macro_steps", LL), ("halvings_total", LL), ("rejections", LL), ("peak", D), ("t_peak", D),
                ("error", ctypes.c_int), ("err_fmu", ctypes.c_int), ("err_call", ctypes.c_int),
                ("err_t", D), ("err_H", D), ("jac", D * 8), ("jac_valid", ctypes.c_int * 2),
                ("jac_attempt", D * 8), ("jac_valid_attempt", ctypes.c_int * 2),
                ("have_prev", ctypes.c_int), ("t_prev", D), ("u_prev", D * 2), ("restart", ctypes.c_int),
                ("restarts", LL), ("have_prev2", ctypes.c_int), ("t_prev2", D), ("u_prev2", D * 2)]


ROLES = ("get", "set", "step", "get_state", "set_state", "free_state")   # harness.system.fmu.FMI_FUNCTIONS


def fmu_functions(fmu: Any) -> nw_fmu:
    """The component, FMI function addresses (ROLES, and fmi2SetRealInputDerivatives for FMI 2.0)
    and FMI version of an FMU (harness.system.fmu.Fmu)."""
    set_der = fmu.function_address("set_input_derivatives") if fmu.fmi == 2 else None
    return nw_fmu(fmu.component_address(), *(fmu.function_address(r) for r in ROLES), set_der, fmu.fmi)


P = ctypes.POINTER
PROTOTYPES = {
    "nw_run": ([P(nw_config), P(nw_state), ctypes.c_void_p, LL, LL, P(LL)], ctypes.c_int),
    "nw_release": ([P(nw_config), P(nw_state)], ctypes.c_int),
    "nw_floor": ([P(nw_config), P(nw_state), D, D, LL, LL], ctypes.c_int),
}


def library(path: Path | None = None) -> Any:
    """The loaded kernel (built first if missing or stale)."""
    return load("newton", path, PROTOTYPES)


class Kernel:
    """One run's configuration and state (the kernel itself keeps none)."""

    def __init__(self, plant: Any, ctrl: Any, vrs: dict[str, list[int]], T: float, h_max: float,
                 tol: float, fd_rel: float, max_iter: int, max_halvings: int, ref_table: Any,
                 ref_eval: Any, control: dict[str, Any] | None = None, refresh: float = 0.25,
                 exponential: tuple[float, tuple[float, float], tuple[float, float]] | None = None,
                 damping: float = 0.0) -> None:
        """plant, ctrl: harness.system.fmu.Fmu (FMI 2.0 or 3.0); vrs: vr_pout, vr_pu, vr_cin, vr_cout,
        vr_cder (the controller's Fmu.input_derivative_vrs), der_order;
        ref_table: a C-contiguous float64 array (cap >= 2, 5); ref_eval(n) -> 0 (a REF_EVAL);
        refresh: the Jacobian is refreshed when the residual fell by less than this factor;
        damping: the bend of the plant's ramp by the history (harness.coupling.newton.ramp);
        exponential: (a, q_f, d) of an exponential reference, computed in the kernel (ref_eval unused);
        control: the error control (rtol, atol (8), safety, fac_min, fac_max, max_rejections,
        force_reject), None for fixed steps."""
        self.lib = library()
        c = nw_config()
        c.plant, c.ctrl = fmu_functions(plant), fmu_functions(ctrl)
        for k, v in vrs.items():
            getattr(c, k)[:] = v
        c.T, c.h_max, c.tol, c.fd_rel, c.refresh = T, h_max, tol, fd_rel, refresh
        c.max_iter, c.max_halvings = max_iter, max_halvings
        if not (ref_table.flags["C_CONTIGUOUS"] and ref_table.dtype == "float64" and ref_table.ndim == 2
                and ref_table.shape[0] >= 2 and ref_table.shape[1] == 5):
            raise ValueError("ref_table: a C-contiguous float64 array of shape (cap >= 2, 5)")
        self._ref_table = ref_table
        c.ref, c.ref_cap = ref_table.ctypes.data, ref_table.shape[0]
        self._ref_eval = ref_eval
        c.ref_eval = ctypes.cast(ref_eval, ctypes.c_void_p).value
        c.force_reject = -1
        c.damping = damping
        if exponential is not None:
            a, qf, d = exponential
            if not (a > 0.0):
                raise ValueError(f"exponential reference: a must be > 0, got {a!r}")
            c.ref_exp_a = a
            c.ref_exp_qf[:] = qf
            c.ref_exp_d[:] = d
        if control is not None:
            c.controlled = 1
            c.atol[:] = control.pop("atol")
            for k, v in control.items():
                setattr(c, k, v)
        self.cfg = c
        self.st = nw_state()
        self._n = LL()

    def run(self, buf_addr: int, cap: int, max_steps: int) -> tuple[int, int]:
        """Continue the run: (status, rows written)."""
        status = self.lib.nw_run(ctypes.byref(self.cfg), ctypes.byref(self.st), buf_addr, cap, max_steps,
                                 ctypes.byref(self._n))
        return status, self._n.value

    def release(self) -> int:
        return self.lib.nw_release(ctypes.byref(self.cfg), ctypes.byref(self.st))

    def floor(self, t0: float, H: float, n_macro: int, n_eval: int) -> int:
        """The FMU-work floor (see nw_floor in newton.h); uses its own state buffers."""
        st = nw_state()
        try:
            return self.lib.nw_floor(ctypes.byref(self.cfg), ctypes.byref(st), t0, H, n_macro, n_eval)
        finally:
            self.lib.nw_release(ctypes.byref(self.cfg), ctypes.byref(st))
