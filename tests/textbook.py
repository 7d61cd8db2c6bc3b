"""An independent textbook two-link RLED arm and the paper's parameter values, typed in.

Written from the usual closed-form two-link formulas (not from fmu_src/model/rled.py), for tests to
check the symbolic model and the plant FMU against.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

Params = Mapping[str, float]

# Section IV of the paper, typed in from docs/paper.md (not read from the code under
# test). TRUE plant: m_e = 3 kg, J and every electrical parameter at +20 % of nominal.
PAPER_TRUE: dict[str, float] = {
    "l1": 0.6, "l2": 1.02, "lc1": 0.37, "lc2": 0.0234, "m1": 18.3, "m2": 28.5,
    "I1": 0.892, "I2": 3.29, "m_e": 3.0, "g": 9.81,
    "J[1]": 9.492, "J[2]": 9.492, "L[1]": 6.24e-3, "L[2]": 6.24e-3, "R[1]": 2.4, "R[2]": 2.4,
    "K_e[1]": 25.2, "K_e[2]": 25.2, "K_PN[1]": 34.56, "K_PN[2]": 34.56,
}
PAPER_NOMINAL: dict[str, float] = {
    **PAPER_TRUE, "m_e": 2.0, "J[1]": 7.91, "J[2]": 7.91, "L[1]": 5.2e-3, "L[2]": 5.2e-3,
    "R[1]": 2.0, "R[2]": 2.0, "K_e[1]": 21.0, "K_e[2]": 21.0, "K_PN[1]": 28.8, "K_PN[2]": 28.8,
}


class TextbookArm:
    """Closed-form two-link RLED arm, independent of fmu_src/model/rled.py."""

    def __init__(self, p: Params) -> None:
        self.p = dict(p)

    def _v(self, base: str) -> np.ndarray:
        return np.array([self.p[f"{base}[1]"], self.p[f"{base}[2]"]])

    def mass(self, q: np.ndarray) -> np.ndarray:
        p = self.p
        c2 = math.cos(q[1])
        l1, l2, lc1, lc2 = p["l1"], p["l2"], p["lc1"], p["lc2"]
        m1, m2, me = p["m1"], p["m2"], p["m_e"]
        m11 = (m1 * lc1**2 + p["I1"]
               + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * c2) + p["I2"]
               + me * (l1**2 + l2**2 + 2.0 * l1 * l2 * c2) + p["J[1]"])
        m12 = m2 * (lc2**2 + l1 * lc2 * c2) + p["I2"] + me * (l2**2 + l1 * l2 * c2)
        m22 = m2 * lc2**2 + p["I2"] + me * l2**2 + p["J[2]"]
        return np.array([[m11, m12], [m12, m22]])

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        p = self.p
        h = -(p["m2"] * p["l1"] * p["lc2"] + p["m_e"] * p["l1"] * p["l2"]) * math.sin(q[1])
        return np.array([[h * qd[1], h * (qd[0] + qd[1])], [-h * qd[0], 0.0]])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        p = self.p
        c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
        a2 = (p["m2"] * p["lc2"] + p["m_e"] * p["l2"]) * p["g"]
        a1 = (p["m1"] * p["lc1"] + (p["m2"] + p["m_e"]) * p["l1"]) * p["g"]
        return np.array([a1 * c1 + a2 * c12, a2 * c12])

    def holding_current(self, q0: np.ndarray) -> np.ndarray:
        return self.gravity(q0) / self._v("K_PN")

    def rhs(self, x: np.ndarray, u: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """x = [q, q_dot, I_P]: M q_ddot + C q_dot + g = K_PN I_P + tau, L I_dot + R I + K_e q_dot = u."""
        q, qd, i_p = x[:2], x[2:4], x[4:]
        qdd = np.linalg.solve(self.mass(q), self._v("K_PN") * i_p + tau - self.coriolis(q, qd) @ qd
                              - self.gravity(q))
        i_dot = (u - self._v("R") * i_p - self._v("K_e") * qd) / self._v("L")
        return np.concatenate([qd, qdd, i_dot])
