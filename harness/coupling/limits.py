"""The step limits of the explicit couplings (derived in harness/coupling/explicit.py): the
current feedback -gamma_I I that crosses the interface through a zero-order hold."""
from __future__ import annotations

import math

from harness.system.pair import current_loop_limit


def h_limit(L: list[float], R: list[float], gamma_I: float) -> float:
    """Gauss-Seidel: h_lim = min_i (L_i/R_i) ln((gamma_I + R_i)/(gamma_I - R_i)) (inf when gamma_I <= R_i)."""
    return current_loop_limit(L, R, gamma_I, lambda g, r: math.log((g + r) / (g - r)))


def h_limit_jacobi(L: list[float], R: list[float], gamma_I: float) -> float:
    """Jacobi: h_J = min_i (L_i/R_i) ln(gamma_I/(gamma_I - R_i)) (inf when gamma_I <= R_i)."""
    return current_loop_limit(L, R, gamma_I, lambda g, r: math.log(g / (g - r)))
