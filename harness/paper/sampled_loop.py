"""The linearised sampled-data loop: where a drive's period and a design are stable, without a run.

The plant is the symbolic model (fmu_src/model/rled.py) linearised at rest at the reference's end
point q_f (q_dot = 0, the current that holds gravity there, u = R I), in x_p = [q, q_dot, I_P];
over one sample the voltage is held, so the plant advances by the exact zero-order hold

    x_p(k+1) = Phi x_p(k) + Gamma u_applied(k),   [[Phi, Gamma], [0, I]] = expm([[A, B], [0, 0]] h).

The controller is the FMU's own discretisation (docs/controller.md, fmu_src/controller/oya_eqs.c):
with q_tilde held over the sample and c = (gamma_e + 1)/beta, its state [s_e, Z] (observer (15),
Z the integral of s_hat) advances exactly,

    s_e(k+1) = e (s_e + c q_tilde) - c q_tilde,          e = exp(-gamma_e h)
    Z(k+1)   = Z + q_tilde h + (s_e + c q_tilde)(1 - e)/gamma_e,

and (30) is a static map of the state and the sampled inputs (linearised: its nominal gravity
term through dg_P_hat/dq at q_f):

    u(k) = -beta gamma_s Gamma_I ((c + 1) q_tilde + s_e + Z) - gamma_I I + Gamma_I dg_hat/dq q_tilde.

With the drive's one-sample delay, the voltage applied over sample k is u(k-1): an extra state of
two voltages. The loop's matrix is the closed-loop map of x = [x_p, s_e, Z (, u_prev)]; the loop
is stable at the period h iff its spectral radius is below 1. The amplifier's limit, the
encoder's rounding and the noise are not in it: they bound or perturb a loop, they do not make an
unstable one stable.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

from fmu_src.model import rled as model
from harness.paper.oya_reference import OyaReference, nominal_vector

N = model.N_Q
SCAN_POINTS = 241          # log-spaced periods scanned for the first unstable one
BISECTIONS = 60


@lru_cache(maxsize=1)
def _jacobians() -> ca.Function:
    """(A, B) = d x_dot / d(x, u) of the plant's right-hand side at (x, u, tau, p)."""
    s = model.make_symbols()
    u = ca.SX.sym("u", N)
    tau = ca.SX.sym("tau", N)
    I_P = ca.SX.sym("I_P", N)
    x = ca.vertcat(s.q, s.q_dot, I_P)
    xdot = model.rhs(s, I_P, u, tau)
    return ca.Function("rled_lin", [x, u, tau, s.p], [ca.jacobian(xdot, x), ca.jacobian(xdot, u)])


@lru_cache(maxsize=1)
def _gravity_gradient() -> ca.Function:
    s = model.make_symbols()
    return ca.Function("dg", [s.q, s.p], [ca.jacobian(model.gravity(s), s.q)])


@dataclass(frozen=True)
class LinearLoop:
    """The linearised plant (A, B) and the controller's constants at one beta."""

    A: np.ndarray            # 6 x 6, x_p = [q, q_dot, I_P]
    B: np.ndarray            # 6 x 2
    beta: float
    gamma_s: float
    gamma_e: float
    gamma_I: float
    Gamma_I: np.ndarray      # (2,)
    K_q: np.ndarray          # 2 x 2: d u_P / d q at a sample (direct feedthrough, the encoder's kick)

    def gains(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K, F, G): u = K [x_p, s_e, Z]; [s_e, Z](k+1) = F [s_e, Z](k) + G q_tilde(k)."""
        c = (self.gamma_e + 1.0) / self.beta
        e = math.exp(-self.gamma_e * h)
        one_minus_e = -math.expm1(-self.gamma_e * h)
        bgG = np.diag(self.beta * self.gamma_s * self.Gamma_I)
        K = np.zeros((N, 3 * N + 2 * N))
        K[:, 0:N] = self.K_q
        K[:, 2 * N:3 * N] = -self.gamma_I * np.eye(N)
        K[:, 3 * N:4 * N] = -bgG
        K[:, 4 * N:5 * N] = -bgG
        I2 = np.eye(N)
        F = np.block([[e * I2, np.zeros((N, N))], [(one_minus_e / self.gamma_e) * I2, I2]])
        G = np.vstack([(e - 1.0) * c * I2, (h + c * one_minus_e / self.gamma_e) * I2])
        return K, F, G


def linearise(plant: Mapping[str, float], controller: Mapping[str, float], beta: float,
              q_f: np.ndarray, tau: np.ndarray | None = None) -> LinearLoop:
    """The loop linearised at rest at q_f (the plant's parameters; the controller's, with beta)."""
    p = model.param_vector(dict(plant))
    tau = np.zeros(N) if tau is None else np.asarray(tau, dtype=float)
    K_PN = np.array([plant["K_PN[1]"], plant["K_PN[2]"]], dtype=float)
    R = np.array([plant["R[1]"], plant["R[2]"]], dtype=float)
    g = np.asarray(model.numeric_functions()["rled_gravity"](q_f, p), dtype=float).ravel()
    I0 = (g - tau) / K_PN                                     # holds the arm at q_f
    x0 = np.concatenate([q_f, np.zeros(N), I0])
    A, B = (np.asarray(m, dtype=float) for m in _jacobians()(x0, R * I0, tau, p))
    params = {"u_bar[1]": 0.0, "u_bar[2]": 0.0, **dict(controller), "beta": float(beta)}
    ref = OyaReference(params)
    dg_hat = np.asarray(_gravity_gradient()(q_f, nominal_vector(params)), dtype=float)
    c = ref.c
    K_q = -np.diag(ref.beta * ref.gamma_s * ref.Gamma_I * (c + 1.0)) + np.diag(ref.Gamma_I) @ dg_hat / ref.rho_Pm_hat
    return LinearLoop(A=A, B=B, beta=float(beta), gamma_s=ref.gamma_s, gamma_e=ref.gamma_e, gamma_I=ref.gamma_I,
                      Gamma_I=np.asarray(ref.Gamma_I, dtype=float), K_q=K_q)


def zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of the exact zero-order hold over h (cached: a design judges many controllers
    on one plant at the same periods)."""
    return _zoh(A.tobytes(), B.tobytes(), B.shape, float(h))


@lru_cache(maxsize=4096)
def _zoh(a: bytes, b: bytes, shape: tuple[int, int], h: float) -> tuple[np.ndarray, np.ndarray]:
    from scipy.linalg import expm
    n, m = shape
    A = np.frombuffer(a).reshape(n, n)
    B = np.frombuffer(b).reshape(n, m)
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * h, B * h
    E = expm(M)
    return E[:n, :n], E[:n, n:]


def loop_matrix(lin: LinearLoop, h: float, delay: int = 0, model_delay: bool = True) -> np.ndarray:
    """The closed loop's one-sample map. delay: the samples between the sample a voltage is
    computed from and the one it applies over (0 or 1); model_delay False leaves that state out
    (a wrong model: the seam the tests use to show that the prediction needs it)."""
    Phi, Gam = zoh(lin.A, lin.B, h)
    K, F, G = lin.gains(h)
    n_p, n_c = 3 * N, 2 * N
    C_q = np.zeros((N, n_p + n_c))
    C_q[:, 0:N] = np.eye(N)
    top = np.hstack([Phi, np.zeros((n_p, n_c))])
    ctrl = np.hstack([np.zeros((n_c, n_p)), F]) + G @ C_q
    if delay == 0 or not model_delay:
        return np.vstack([top + Gam @ K, ctrl])
    if delay != 1:
        raise ValueError(f"delay {delay}: the loop models 0 or 1 samples")
    n = n_p + n_c
    M = np.zeros((n + N, n + N))
    M[:n_p, :n] = top[:, :n]
    M[:n_p, n:] = Gam
    M[n_p:n, :n] = ctrl
    M[n:, :n] = K
    return M


def spectral_radius(lin: LinearLoop, h: float, delay: int = 0, model_delay: bool = True) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(loop_matrix(lin, h, delay, model_delay)))))


def stability_limit(lin: LinearLoop, delay: int = 0, model_delay: bool = True,
                    h_min: float = 1e-9, h_max: float = 1.0, points: int = SCAN_POINTS) -> float:
    """The longest period below which the loop is stable at every period scanned: the first
    unstable period of a log-spaced scan from h_min, then a bisection (in log h) to it. 0 when
    h_min is already unstable, h_max when none is."""
    hs = np.geomspace(h_min, h_max, points)
    prev = None
    for h in hs:
        if spectral_radius(lin, float(h), delay, model_delay) >= 1.0:
            if prev is None:
                return 0.0
            lo, hi = prev, float(h)
            for _ in range(BISECTIONS):
                mid = math.sqrt(lo * hi)
                lo, hi = (mid, hi) if spectral_radius(lin, mid, delay, model_delay) < 1.0 else (lo, mid)
                if hi / lo < 1.0 + 1e-9:
                    break
            return lo
        prev = float(h)
    return h_max


def encoder_kick(lin: LinearLoop, encoder_bits: int) -> float:
    """The largest change of a channel's u_P [V] that one encoder count of one joint makes at a
    sample (the direct feedthrough d u_P / d q times 2 pi / 2^bits); 0 for an ideal encoder."""
    if encoder_bits <= 0:
        return 0.0
    return float(np.max(np.abs(lin.K_q))) * 2.0 * math.pi / 2.0 ** encoder_bits
