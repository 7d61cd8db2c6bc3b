"""ctypes binding of the C stepping kernel (harness/coupling/kernels/fastloop.c).

The kernel runs the explicit schemes' inner loop (harness/coupling/explicit.py) in C: it calls the FMUs' own
fmi2GetReal / fmi2SetReal / fmi2DoStep (FMI 3.0: fmi3GetFloat64 / fmi3SetFloat64 / fmi3DoStep,
per FMU), the function pointers of the libraries fmpy loaded,
with the components fmpy instantiated, in exactly the order of the Python reference loop, and
writes the same block buffer. fmpy still extracts, loads, instantiates and initialises.

fl_block_stats also copies the reference into the rows and takes, while stepping, what the master
otherwise computes with numpy per block (the abs-max of every column, ||q_tilde|| of every row and
its argmax), with the same IEEE operations (no contraction), so bitwise the same.

Built and loaded by harness/coupling/kernels/build.py (build/kernel/libfastloop.so).
"""
from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

from harness.coupling.kernels.build import load


class fl_fmu(ctypes.Structure):
    """fastloop.h's fl_fmu (get, set, step: unions of the FMI 2.0 / 3.0 function pointers)."""
    _fields_ = [("comp", ctypes.c_void_p), ("get", ctypes.c_void_p), ("set", ctypes.c_void_p),
                ("step", ctypes.c_void_p), ("fmi", ctypes.c_int)]


class fl_config(ctypes.Structure):
    _fields_ = [("plant", fl_fmu), ("ctrl", fl_fmu),
                ("vr_pout", ctypes.c_void_p), ("vr_cin", ctypes.c_void_p), ("vr_cout", ctypes.c_void_p),
                ("vr_pin", ctypes.c_void_p),
                ("n_pout", ctypes.c_size_t), ("n_cin", ctypes.c_size_t), ("n_cout", ctypes.c_size_t),
                ("n_pin", ctypes.c_size_t), ("width", ctypes.c_size_t), ("off_pout", ctypes.c_size_t),
                ("off_cin", ctypes.c_size_t), ("off_cout", ctypes.c_size_t), ("off_u", ctypes.c_size_t),
                ("h", ctypes.c_double), ("jacobi", ctypes.c_int)]


class fl_result(ctypes.Structure):
    _fields_ = [("failed", ctypes.c_int), ("j", ctypes.c_longlong), ("call", ctypes.c_int),
                ("status", ctypes.c_int)]


class fl_stats(ctypes.Structure):
    _fields_ = [("qd", ctypes.c_void_p), ("qdd", ctypes.c_void_p), ("ld", ctypes.c_size_t),
                ("off_ref", ctypes.c_size_t), ("col_q", ctypes.c_size_t * 2), ("col_qd", ctypes.c_size_t * 2),
                ("amax", ctypes.c_void_p), ("nrm", ctypes.c_void_p), ("max_nrm", ctypes.c_double),
                ("j_max", ctypes.c_longlong), ("rows", ctypes.c_longlong)]


P, LL, V, SZ, INT = ctypes.POINTER, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int
PROTOTYPES = {
    "fl_block": ([P(fl_config), LL, LL, LL, V, V, P(fl_result)], INT),
    "fl_block_stats": ([P(fl_config), LL, LL, LL, V, V, P(fl_stats), P(fl_result)], INT),
    "fl_bare": ([P(fl_config), LL, LL, V, V, P(fl_result)], INT),
    "fl_bare_ref": ([P(fl_config), LL, LL, V, V, V, SZ, SZ, V, P(fl_result)], INT),
    "fl_time_dostep": ([P(fl_fmu), ctypes.c_double, ctypes.c_double, LL], INT),
}


def library(path: Path | None = None) -> Any:
    """The loaded kernel (built first if missing or stale)."""
    return load("fastloop", path, PROTOTYPES)


def fmi_functions(fmu: Any) -> fl_fmu:
    """The component, the get/set/doStep addresses (fmi2GetReal/SetReal/DoStep or
    fmi3GetFloat64/SetFloat64/DoStep) and the FMI version of an FMU (harness.system.fmu.Fmu, or
    anything with its fmi, component_address() and function_address(role))."""
    return fl_fmu(fmu.component_address(), *(fmu.function_address(r) for r in ("get", "set", "step")), fmu.fmi)


class Kernel:
    """One coupled pair's configuration, ready to run blocks."""

    def __init__(self, plant: Any, ctrl: Any, vrs: tuple[list[int], list[int], list[int], list[int]],
                 width: int, offsets: tuple[int, int, int, int], h: float, jacobi: bool) -> None:
        self.lib = library()
        VR = ctypes.c_uint
        self._vr = [(VR * len(v))(*v) for v in vrs]
        c = fl_config()
        c.plant, c.ctrl = fmi_functions(plant), fmi_functions(ctrl)
        c.vr_pout, c.vr_cin, c.vr_cout, c.vr_pin = (ctypes.addressof(a) for a in self._vr)
        c.n_pout, c.n_cin, c.n_cout, c.n_pin = (len(v) for v in vrs)
        c.width = width
        c.off_pout, c.off_cin, c.off_cout, c.off_u = offsets
        c.h, c.jacobi = h, int(bool(jacobi))
        self.cfg = c
        self.u_prev = (ctypes.c_double * len(vrs[3]))()
        self.res = fl_result()
        self._cfg_p = ctypes.byref(self.cfg)
        self._res_p = ctypes.byref(self.res)

    def block(self, k0: int, m: int, steps: int, buf_addr: int) -> fl_result | None:
        """Run one block; None on success, else the failure (row j, call 0..5, status)."""
        if self.lib.fl_block(self._cfg_p, k0, m, steps, buf_addr, ctypes.addressof(self.u_prev), self._res_p):
            return self.res
        return None

    def with_stats(self, off_ref: int, col_q: tuple[int, int], col_qd: tuple[int, int], rows: int) -> None:
        """Prepare block_stats: the reference goes to columns off_ref .. off_ref+3 of each row,
        ||q_tilde|| is taken from the columns col_q minus col_qd; blocks of at most rows rows.
        The results land in self.amax (width doubles), self.nrm (rows doubles) and self.stats."""
        self.amax = (ctypes.c_double * self.cfg.width)()
        self.nrm = (ctypes.c_double * rows)()
        s = fl_stats()
        s.off_ref = off_ref
        s.col_q[0], s.col_q[1] = col_q
        s.col_qd[0], s.col_qd[1] = col_qd
        s.amax, s.nrm = ctypes.addressof(self.amax), ctypes.addressof(self.nrm)
        self.stats = s
        self._stats_p = ctypes.byref(s)
        self._rows = rows

    def block_stats(self, k0: int, m: int, steps: int, buf_addr: int, qd_addr: int, qdd_addr: int,
                    ld: int) -> fl_result | None:
        """block() with the reference (2 rows of ld doubles each at qd_addr, qdd_addr) copied into
        the rows and the block's statistics taken while stepping (fastloop.h fl_stats; after
        with_stats). None on success, else the failure."""
        if m > self._rows:
            raise ValueError(f"block of {m} rows, with_stats() was given {self._rows}")
        s = self.stats
        s.qd, s.qdd, s.ld = qd_addr, qdd_addr, ld
        if self.lib.fl_block_stats(self._cfg_p, k0, m, steps, buf_addr, ctypes.addressof(self.u_prev),
                                   self._stats_p, self._res_p):
            return self.res
        return None

    def bare(self, k0: int, steps: int, ref: tuple[int, int, int, int] | None = None) -> fl_result | None:
        """The same calls, no recording (one row of scratch). ref = (qd_addr, qdd_addr, ld, off_ref):
        the controller's reference as data (fl_bare_ref), else it gets q_d = 0 (fl_bare)."""
        row = (ctypes.c_double * self.cfg.width)()
        if ref is None:
            failed = self.lib.fl_bare(self._cfg_p, k0, steps, ctypes.addressof(row), ctypes.addressof(self.u_prev),
                                      self._res_p)
        else:
            failed = self.lib.fl_bare_ref(self._cfg_p, k0, steps, ctypes.addressof(row), *ref,
                                          ctypes.addressof(self.u_prev), self._res_p)
        return self.res if failed else None
