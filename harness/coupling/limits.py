"""The step limits of the explicit couplings (derived in harness/coupling/explicit.py): the
current feedback -gamma_I I that crosses the interface through a zero-order hold."""
from __future__ import annotations

import math

import numpy as np

from harness.system.pair import current_loop_limit


def h_limit(L: list[float], R: list[float], gamma_I: float) -> float:
    """Gauss-Seidel: h_lim = min_i (L_i/R_i) ln((gamma_I + R_i)/(gamma_I - R_i)) (inf when gamma_I <= R_i)."""
    return current_loop_limit(L, R, gamma_I, lambda g, r: math.log((g + r) / (g - r)))


def h_limit_jacobi(L: list[float], R: list[float], gamma_I: float) -> float:
    """Jacobi: h_J = min_i (L_i/R_i) ln(gamma_I/(gamma_I - R_i)) (inf when gamma_I <= R_i)."""
    return current_loop_limit(L, R, gamma_I, lambda g, r: math.log(g / (g - r)))


def h_limit_delayed(L: list[float], R: list[float], gamma_I: float, delay: int) -> float:
    """The limit with the controller's output applied `delay` samples after the sample it was
    computed from (0: Gauss-Seidel, 1: Jacobi or Gauss-Seidel with delay_samples = 1, 2: Jacobi
    with it): I_{k+1} = a I_k - b I_{k-delay}, stable while every root of
    z^(delay+1) - a z^delay + b = 0 is inside the unit circle (a = e^{-Rh/L}, b = (gamma_I/R)(1 - a));
    the closed forms for 0 and 1, a bisection on h below the one-sample limit beyond."""
    if delay == 0:
        return h_limit(L, R, gamma_I)
    if delay == 1:
        return h_limit_jacobi(L, R, gamma_I)

    def stable(x: float, g: float, r: float) -> bool:
        a = math.exp(-x)
        poly = np.zeros(delay + 2)
        poly[0], poly[1], poly[-1] = 1.0, -a, (g / r) * (1.0 - a)
        return bool(np.max(np.abs(np.roots(poly))) < 1.0)

    def term(g: float, r: float) -> float:
        lo, hi = 0.0, math.log(g / (g - r))   # x = R h / L; stable below the one-sample limit's
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if stable(mid, g, r) else (lo, mid)
        return lo

    return current_loop_limit(L, R, gamma_I, term)
