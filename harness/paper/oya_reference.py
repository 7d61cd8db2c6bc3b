"""Independent reference of the controller of Oya, Su, Kobayashi (2004), Theorem 1.

Written from the paper and docs/paper.md, not from the C code of the controller FMU, so
that tests can compare the two. Everything is in the ORIGINAL coordinates of the observer (15):

    s_hat  = ((gamma_e + 1)/beta + 1) q_tilde + s_e                          (15)
    s_e'   = gamma_e q_tilde - gamma_e s_hat,  s_e(0) = -((gamma_e + 1)/beta) q_tilde(0)
    u      = -beta gamma_s Gamma_I (s_hat + Z) - gamma_I I + Gamma_I g_hat(q) + K_e_hat q_d_dot
    Z'     = s_hat, Z(0) = 0   (Z is the integral of s_hat in (30))
    u_P    = u + u_bar,  I = I_P - I_P(0),  Gamma_I = (gamma_I + R_hat) rho_Pm_hat / K_PN_hat
    g_hat(q) = (g_P_hat(q) - g_P_hat(q(0))) / rho_Pm_hat                     (3)

with the gains (29). The state of the controller is x = [s_e[1], s_e[2], Z[1], Z[2]].

Three ways to advance it are offered:

- `OyaReference.derivative`: the right-hand side of the ODE, so that a harness can couple the
  controller to the plant in one monolithic (stiff) solve; `state_matrix`/`input_matrix` give
  its constant Jacobians.
- `OyaReference.exact_step`: the exact solution over a step with q_tilde held, through the
  matrix exponential (scipy.linalg.expm) of the per-joint linear system in [s_e, Z], float64.
- `HighPrecisionObserver`: the same exact step in closed form, evaluated with the standard
  library's `decimal` at 50 significant digits, as the yardstick for round-off.

Parameter dictionaries use the controller FMU's variable names (`beta`, `gamma_s1`, `L_hat[1]`,
...); the nominal plant model M_P_hat(q), g_P_hat(q) is the project's CasADi model
(`fmu_src.model.rled`), evaluated at the `*_hat` values.
"""
from __future__ import annotations

import decimal
import math
from dataclasses import dataclass
from decimal import Decimal
from functools import lru_cache
from typing import Mapping, Sequence, TypeVar

import casadi as ca
import numpy as np

from fmu_src.model.rled import PARAM_NAMES, numeric_functions

Num = TypeVar("Num", float, Decimal)

N_JOINTS = 2
GS_NAMES = tuple(f"gamma_s{i}" for i in range(1, 5))
GE_NAMES = tuple(f"gamma_e{i}" for i in range(1, 6))
GI_NAMES = tuple(f"gamma_I{i}" for i in range(1, 6))


def gains_29(beta: Num, gamma_0: Num, gs: Sequence[Num], ge: Sequence[Num], gI: Sequence[Num],
             rho_l: Num) -> tuple[Num, Num, Num]:
    """(gamma_s, gamma_e, gamma_I) of (29). Works with floats and with Decimals."""
    b, g0 = beta, gamma_0
    gamma_s = gs[0] * g0 * b * b + gs[1] * g0 * b + gs[2] * b + gs[3]
    gamma_e = ge[0] * gamma_s + ge[1] * g0 * b * b + ge[2] * g0 * b + ge[3] * b + ge[4]
    gamma_I = (gI[0] * gamma_s + gI[1] * gamma_e + gI[2] * b * b + rho_l * b / 4 + gI[3]
               + gI[4] / (gamma_s * gamma_s))
    return gamma_s, gamma_e, gamma_I


def _vec(x):  # noqa: ANN001, ANN202
    """A float array; a CasADi symbolic column passes through, so that output() and derivative()
    also build the expressions of the monolithic solve (harness/paper/monolithic.py)."""
    return x if isinstance(x, (ca.SX, ca.MX)) else np.asarray(x, dtype=float)


def _const(v: np.ndarray, like):  # noqa: ANN001, ANN202
    """v as a constant that combines elementwise with `like` (numpy or CasADi)."""
    return ca.DM(v) if isinstance(like, (ca.SX, ca.MX)) else v


def hat_name(plant_name: str) -> str:
    """The controller's name of a nominal plant value: "L[1]" -> "L_hat[1]", "m_e" -> "m_e_hat"."""
    base, bracket, rest = plant_name.partition("[")
    return f"{base}_hat{bracket}{rest}"


def nominal_vector(params: Mapping[str, float]) -> list[float]:
    """The nominal parameter vector p_hat, in fmu_src.model.rled.PARAM_NAMES order."""
    return [float(params[hat_name(n)]) for n in PARAM_NAMES]


@lru_cache(maxsize=1)
def _model() -> dict:
    return numeric_functions()


def mass_matrix_hat(params: Mapping[str, float], q: Sequence[float]) -> np.ndarray:
    """Nominal inertia matrix M_P_hat(q)."""
    return np.array(_model()["rled_mass"](list(q), nominal_vector(params)), dtype=float)


def gravity_hat(params: Mapping[str, float], q: Sequence[float]) -> np.ndarray:
    """Nominal (un-normalised) gravity vector g_P_hat(q) (symbolic for a symbolic q)."""
    if isinstance(q, (ca.SX, ca.MX)):
        return _model()["rled_gravity"](q, nominal_vector(params))
    return np.array(_model()["rled_gravity"](list(q), nominal_vector(params)), dtype=float).ravel()


def rho_Pm(params: Mapping[str, float], n_grid: int = 4096) -> float:
    """rho_Pm_hat = min over q of the smallest eigenvalue of M_P_hat(q).

    M_P of a two-link arm depends on q2 only; q1 is fixed at 0. Method: numpy's symmetric
    eigenvalue solver on a dense grid of n_grid points over one turn of q2, then a golden-section
    search on the two grid cells around the best point, to |dq2| < 1e-11 rad. lambda_min is
    smooth near its minimum, so the value error is round-off.
    """
    return _rho_Pm(tuple(nominal_vector(params)), n_grid)


@lru_cache(maxsize=16)
def _rho_Pm(p_hat: tuple[float, ...], n_grid: int) -> float:
    """rho_Pm of the nominal vector p_hat (cached: every case of a scenario shares it)."""
    p = list(p_hat)
    mass = _model()["rled_mass"]
    q2 = np.linspace(0.0, 2.0 * np.pi, n_grid, endpoint=False)
    Ms = np.array(mass.map(n_grid)(np.vstack([np.zeros(n_grid), q2]), np.tile(np.array(p)[:, None], (1, n_grid))))
    Ms = Ms.reshape(2, n_grid, 2).transpose(1, 0, 2)  # (n, 2, 2)
    lam = np.linalg.eigvalsh(Ms)[:, 0]
    k = int(np.argmin(lam))
    dq = q2[1] - q2[0]

    def lam_min(x: float) -> float:
        return float(np.linalg.eigvalsh(np.array(mass([0.0, x], p), dtype=float))[0])

    return float(min(golden_min(lam_min, q2[k] - dq, q2[k] + dq, 1e-11), lam[k]))


def golden_min(f, a: float, b: float, xtol: float) -> float:  # noqa: ANN001
    """min of a unimodal f on [a, b] by golden-section search, to an interval below xtol (the
    least value seen; scipy.optimize's import alone took 0.2 s of every paper run)."""
    r = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - r * (b - a), a + r * (b - a)
    fc, fd = f(c), f(d)
    best = min(fc, fd)
    while b - a > xtol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - r * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + r * (b - a)
            fd = f(d)
        best = min(best, fc, fd)
    return best


@dataclass(frozen=True)
class Latch:
    """What the controller latches from its inputs at the end of initialisation."""
    q0: np.ndarray
    I_P0: np.ndarray
    g_P0: np.ndarray  # g_P_hat(q(0))


class OyaReference:
    """The controller (15), (29), (30) in original coordinates, state x = [s_e(2), Z(2)].

    `initial_state` also latches q(0), I_P(0) (and g_P_hat(q(0))) in the object: they are
    constants of the ODE, not states. Call it before `output`.

    Precision: in float64, s_hat = (c + 1) q_tilde + s_e with c = (gamma_e + 1)/beta (about 6e3 at
    beta = 20) cancels two numbers c times larger than s_hat, so s_hat from `output` carries a
    relative error of order c * 1e-16. That is the price of the original coordinates and is
    harmless in an ODE solve; for round-off comparisons use HighPrecisionObserver.
    """

    def __init__(self, params: Mapping[str, float]) -> None:
        self.params = dict(params)
        P = self.params
        self.beta = float(P["beta"])
        self.gamma_0 = float(P["gamma_0"])
        L_hat = np.array([P["L_hat[1]"], P["L_hat[2]"]], dtype=float)
        # rho_l = 0 means the nominal ||L_hat|| (L diagonal: its largest entry)
        self.rho_l = float(P["rho_l"]) if float(P["rho_l"]) > 0.0 else float(np.max(L_hat))
        self.gamma_s, self.gamma_e, self.gamma_I = gains_29(
            self.beta, self.gamma_0, [float(P[n]) for n in GS_NAMES], [float(P[n]) for n in GE_NAMES],
            [float(P[n]) for n in GI_NAMES], self.rho_l)
        self.rho_Pm_hat = rho_Pm(P)
        self.R_hat = np.array([P["R_hat[1]"], P["R_hat[2]"]], dtype=float)
        self.K_PN_hat = np.array([P["K_PN_hat[1]"], P["K_PN_hat[2]"]], dtype=float)
        self.K_e_hat = np.array([P["K_e_hat[1]"], P["K_e_hat[2]"]], dtype=float)
        self.u_bar = np.array([P["u_bar[1]"], P["u_bar[2]"]], dtype=float)
        # (30) with K_N_hat = K_PN_hat / rho_Pm_hat, (3)
        self.K_N_hat = self.K_PN_hat / self.rho_Pm_hat
        self.Gamma_I = (self.gamma_I + self.R_hat) / self.K_N_hat
        self.c = (self.gamma_e + 1.0) / self.beta  # s_hat = (c + 1) q_tilde + s_e
        self.latch: Latch | None = None

    # -------------------------------------------------------------- initialisation
    def initial_state(self, q0: Sequence[float], qd0: Sequence[float], I_P0: Sequence[float]) -> np.ndarray:
        """x(0) = [s_e(0), Z(0)] with s_e(0) = -((gamma_e + 1)/beta) q_tilde(0), Z(0) = 0; latches
        q(0), I_P(0), g_P_hat(q(0))."""
        q0a, qd0a = np.asarray(q0, dtype=float), np.asarray(qd0, dtype=float)
        self.latch = Latch(q0=q0a.copy(), I_P0=np.asarray(I_P0, dtype=float).copy(),
                           g_P0=gravity_hat(self.params, q0a))
        return np.concatenate([-self.c * (q0a - qd0a), np.zeros(N_JOINTS)])

    # -------------------------------------------------------------- algebraic parts
    def s_hat(self, state: np.ndarray, q: Sequence[float], q_d: Sequence[float]) -> np.ndarray:
        """(15): s_hat = ((gamma_e + 1)/beta + 1) q_tilde + s_e."""
        qt = _vec(q) - _vec(q_d)
        return (self.c + 1.0) * qt + state[:N_JOINTS]

    def g_hat(self, q: Sequence[float]) -> np.ndarray:
        """Normalised nominal gravity (3): (g_P_hat(q) - g_P_hat(q(0))) / rho_Pm_hat."""
        assert self.latch is not None, "call initial_state first"
        return (gravity_hat(self.params, q) - _const(self.latch.g_P0, q)) / self.rho_Pm_hat

    def law_terms(self, s_hat: Sequence[float], Z: Sequence[float], q: Sequence[float], I_P: Sequence[float],
                  q_d_dot: Sequence[float]) -> np.ndarray:
        """The five terms of u_P = u + u_bar, u of (30), one row each: -beta gamma_s Gamma_I (s_hat + Z),
        -gamma_I I, Gamma_I g_hat(q), K_e_hat q_d_dot, u_bar (columns: joints)."""
        return np.vstack(self._terms(s_hat, Z, q, I_P, q_d_dot))

    def _terms(self, s_hat, Z, q, I_P, q_d_dot) -> list:  # noqa: ANN001
        assert self.latch is not None, "call initial_state first"
        I = _vec(I_P) - _const(self.latch.I_P0, I_P)
        sZ = _vec(s_hat) + _vec(Z)
        G = _const(self.Gamma_I, sZ)
        return [-self.beta * self.gamma_s * G * sZ, -self.gamma_I * I, G * self.g_hat(q),
                _const(self.K_e_hat, sZ) * _vec(q_d_dot), _const(self.u_bar, sZ)]

    def law(self, s_hat: Sequence[float], Z: Sequence[float], q: Sequence[float], I_P: Sequence[float],
            q_d_dot: Sequence[float]) -> np.ndarray:
        """u_P = u + u_bar with u of (30), from s_hat and Z = integral of s_hat."""
        terms = self._terms(s_hat, Z, q, I_P, q_d_dot)
        total = terms[0]
        for term in terms[1:]:
            total = total + term
        return total

    def output(self, state: np.ndarray, q: Sequence[float], I_P: Sequence[float], q_d: Sequence[float],
               q_d_dot: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(u_P, s_hat) at state x = [s_e, Z] and the given inputs."""
        s_hat = self.s_hat(state, q, q_d)
        return self.law(s_hat, state[N_JOINTS:], q, I_P, q_d_dot), s_hat

    # -------------------------------------------------------------- dynamics
    def state_matrix(self) -> np.ndarray:
        """d(x')/dx, constant: s_e' = -gamma_e s_e - gamma_e c q_tilde, Z' = s_e + (c + 1) q_tilde."""
        A = np.zeros((2 * N_JOINTS, 2 * N_JOINTS))
        for i in range(N_JOINTS):
            A[i, i] = -self.gamma_e
            A[N_JOINTS + i, i] = 1.0
        return A

    def input_matrix(self) -> np.ndarray:
        """d(x')/d(q_tilde), constant (d/dq = this, d/dq_d = minus this)."""
        B = np.zeros((2 * N_JOINTS, N_JOINTS))
        for i in range(N_JOINTS):
            B[i, i] = -self.gamma_e * self.c  # gamma_e q_tilde - gamma_e (c + 1) q_tilde
            B[N_JOINTS + i, i] = self.c + 1.0
        return B

    def derivative(self, state: np.ndarray, q: Sequence[float], q_d: Sequence[float]) -> np.ndarray:
        """x' of (15) and of Z' = s_hat."""
        qt = _vec(q) - _vec(q_d)
        s_hat = self.s_hat(state, q, q_d)
        se_dot = self.gamma_e * qt - self.gamma_e * s_hat
        if isinstance(s_hat, (ca.SX, ca.MX)):
            return ca.vertcat(se_dot, s_hat)
        return np.concatenate([se_dot, s_hat])

    def exact_step(self, state: np.ndarray, q_tilde_held: Sequence[float], h: float) -> np.ndarray:
        """x(t + h) for q_tilde held over [t, t + h]: expm of the augmented per-joint system
        d/dt [s_e, Z, 1] = [[-gamma_e, 0, -gamma_e c qt], [1, 0, (c + 1) qt], [0, 0, 0]] [s_e, Z, 1]."""
        from scipy.linalg import expm   # here: only the tests' exact steps need it
        qt = np.asarray(q_tilde_held, dtype=float)
        out = np.empty(2 * N_JOINTS)
        for i in range(N_JOINTS):
            M = np.array([[-self.gamma_e, 0.0, -self.gamma_e * self.c * qt[i]],
                          [1.0, 0.0, (self.c + 1.0) * qt[i]],
                          [0.0, 0.0, 0.0]]) * h
            y = expm(M) @ np.array([state[i], state[N_JOINTS + i], 1.0])
            out[i], out[N_JOINTS + i] = y[0], y[1]
        return out


class HighPrecisionObserver:
    """(15) and the integral of s_hat for one joint, in original coordinates, in `decimal`
    arithmetic (50 digits): the exact solution for q_tilde held over each step,

        s_e(t + h) = E s_e(t) + (E - 1) c qt,                E = exp(-gamma_e h)
        Z(t + h)   = Z(t) + (c + 1) qt h + s_e(t) (1 - E)/gamma_e + c qt ((1 - E)/gamma_e - h)

    from s_e' = -gamma_e s_e - gamma_e c qt, Z' = (c + 1) qt + s_e. Inputs are floats (converted
    exactly); the gains (29) are recomputed in decimal from the float design parameters.
    """

    PREC = 50

    def __init__(self, params: Mapping[str, float]) -> None:
        self.ctx = decimal.Context(prec=self.PREC)
        def D(name: str) -> Decimal:
            return Decimal(float(params[name]))  # exact: every float is a finite decimal

        with decimal.localcontext(self.ctx):
            L_max = max(D("L_hat[1]"), D("L_hat[2]"))
            rho_l = D("rho_l") if D("rho_l") > 0 else L_max
            self.beta = D("beta")
            self.gamma_s, self.gamma_e, self.gamma_I = gains_29(
                self.beta, D("gamma_0"), [D(n) for n in GS_NAMES], [D(n) for n in GE_NAMES],
                [D(n) for n in GI_NAMES], rho_l)
            self.c = (self.gamma_e + 1) / self.beta
        self.s_e = Decimal(0)
        self.Z = Decimal(0)
        self._E: dict[float, Decimal] = {}

    def start(self, q_tilde0: float) -> None:
        with decimal.localcontext(self.ctx):
            self.s_e = -self.c * Decimal(q_tilde0)
            self.Z = Decimal(0)

    def s_hat(self, q_tilde: float) -> Decimal:
        with decimal.localcontext(self.ctx):
            return (self.c + 1) * Decimal(q_tilde) + self.s_e

    def step(self, q_tilde_held: float, h: float) -> None:
        with decimal.localcontext(self.ctx):
            hd = Decimal(h)
            E = self._E.get(h)
            if E is None:
                E = self._E[h] = (-self.gamma_e * hd).exp()
            qt = Decimal(q_tilde_held)
            s_e0 = self.s_e
            self.s_e = E * s_e0 + (E - 1) * self.c * qt
            self.Z = (self.Z + (self.c + 1) * qt * hd + s_e0 * (1 - E) / self.gamma_e
                      + self.c * qt * ((1 - E) / self.gamma_e - hd))
