"""The constants of the tracking-error bound (40), computed from the symbolic plant model.

(40):  ||q_tilde(t)||^2 <= eps_q^-1 exp(-beta t / 2) V(0) + delta / (eps_q beta)

eps_q (first line of (34)) = 3 rho_m + rho_f + 4 rho_b rho_d1 + 5 + rho_q4^2, with
rho_q4^2 = rho_m + rho_g1 + rho_f rho_d1 (26). The rho's are the bounds of P1, P3, P5, P6 and A3
for the NORMALISED true plant (3): M = M_P / rho_Pm, B = B_P / rho_Pm,
g = (g_P - g_P(q(0))) / rho_Pm, with rho_Pm = min over q of lambda_min(M_P(q)):

- rho_m  = sup_q lambda_max(M(q))                       (P3; rho_m lower = 1 by construction)
- rho_b  = sup_q sup_{|x|=|y|=1} |B(q, x) y|            (P1)
- rho_f  = sup_q sup_{|a|=|b|=1} |f(a, b)|, f_k = a^T dM/dq_k b  (P6)
- rho_g1 = sup_q |dg/dq|_2                              (P5)
- rho_d1 = sup_t |q_d_dot(t)|                           (A3, from the trajectory)

Every sup over q is taken on a grid of (q1, q2) over a full turn each (and, for rho_b and
rho_f, the unit directions as angles), then refined by a shrinking grid around the best point
(sup_periodic); the functions are smooth and periodic, so the refined value is the sup to about
1e-10 relative. An angle a function is found not to depend on (joint_dependence: M, B and dM/dq
do not change with q1) is left out of the grid.
The matrices come from fmu_src/model/rled.py (the same expressions the plant FMU is generated from).

V(0), from (41)-(42) at t = 0 with q_dot(0) = 0, I(0) = 0, q_d_dot(0) = 0 and the observer's
initial value: s(0) = q_tilde(0) (8); s_hat(0) = q_tilde(0) (15), so s_tilde(0) = 0;
I_F(0) = I(0) = 0 and I_Fd(0) = -beta gamma_s K_N_hat^-1 q_tilde(0) (14, g_hat(q(0)) = 0), so
I_tilde_F(0) = q_tilde(0) (16); h_qi(0) = h_I1(0) = 0 (27). Hence

    V(0) = q_tilde(0)^T M(q(0)) q_tilde(0) + eps_q |q_tilde(0)|^2 + q_tilde(0)^T L q_tilde(0),

independent of beta and gamma_s, as the paper says after (48).

delta is only said to exist. For one run the smallest delta that makes (40) hold at every
recorded time is delta_beta = beta * max(0, max_t [eps_q |q_tilde(t)|^2 - exp(-beta t/2) V(0)]).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Callable

import casadi as ca
import numpy as np

from fmu_src.model import rled as model

GRID = 73          # points per full turn of each joint angle (5 degrees)
ANGLE_GRID = 24    # points per half turn of a unit direction (7.5 deg): the norms are trig polynomials of
                   # degree 2 in the angle, at most two maxima a half turn; 72 gave the same sups


@dataclass(frozen=True)
class BoundConstants:
    rho_Pm: float
    rho_m: float
    rho_b: float
    rho_f: float
    rho_g1: float
    rho_d1: float
    rho_q4: float
    eps_q: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@lru_cache(maxsize=1)
def model_functions() -> dict[str, ca.Function]:
    """The model's functions the sups are taken of: M(q, p), dg/dq(q, p), B(q, x) y and
    f(q, a, b) (the module docstring)."""
    s = model.make_symbols()
    M = model.mass_matrix(s)
    g = model.gravity(s)
    x = ca.SX.sym("x", model.N_Q)
    y = ca.SX.sym("y", model.N_Q)
    # B(q, x) y: the Coriolis matrix at velocity x applied to y (P1)
    s_x = model.Symbols(q=s.q, q_dot=x, p=s.p)
    Bxy = model.coriolis_matrix(s_x) @ y
    dM = [ca.jacobian(M[:, j], s.q) for j in range(model.N_Q)]
    # f(a, b)_k = a^T (dM/dq_k) b (P6)
    a = ca.SX.sym("a", model.N_Q)
    b = ca.SX.sym("b", model.N_Q)
    f = ca.vertcat(*[a.T @ ca.horzcat(*[dM[j][:, k] for j in range(model.N_Q)]) @ b
                     for k in range(model.N_Q)])
    return {
        "M": ca.Function("M", [s.q, s.p], [M]),
        "dg": ca.Function("dg", [s.q, s.p], [ca.jacobian(g, s.q)]),
        "Bxy": ca.Function("Bxy", [s.q, x, y, s.p], [Bxy]),
        "f": ca.Function("f", [s.q, a, b, s.p], [f]),
    }


def sup_periodic(fun: Callable[[np.ndarray], np.ndarray], axes: list[np.ndarray], rounds: int = 16) -> float:
    """sup of a smooth periodic fun (points (n, d) -> values (n,)): the best point of the grid
    `axes`, refined by a shrinking grid around the best point so far (7 points per axis over
    +- one spacing, then the spacing / 3; one vectorised call per round, 3^-16 of the grid's
    spacing (about 1e-9 rad) after 16 rounds: the paper's constants are then the same to 1e-15
    as after 24; a local Nelder-Mead made hundreds of scalar calls for the same)."""
    mesh = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], axis=1)
    vals = np.asarray(fun(pts), dtype=float)
    best, z = float(vals.max()), pts[int(np.argmax(vals))]
    step = np.array([float(a[1] - a[0]) if len(a) > 1 else 0.0 for a in axes])
    # a single-point axis (an angle the function does not depend on) gets no offsets: 7 copies of
    # every candidate would only repeat its evaluation
    offsets = np.stack([m.ravel() for m in np.meshgrid(*[np.linspace(-1.0, 1.0, 7) if len(a) > 1 else np.zeros(1)
                                                         for a in axes], indexing="ij")], axis=1)
    for _ in range(rounds):
        cand = z[None, :] + offsets * step[None, :]
        v = np.asarray(fun(cand), dtype=float)
        k = int(np.argmax(v))
        if v[k] > best:
            best, z = float(v[k]), cand[k]
        step = step / 3.0
    return best


def turn(n: int) -> np.ndarray:
    """n angles over a full turn, both ends included."""
    return np.linspace(-np.pi, np.pi, n)


INVARIANCE_TOL = 1e-12   # relative change of a value over a turn of an angle that counts as none


def joint_dependence(f: ca.Function, p: list[float], samples: int = 16) -> tuple[bool, ...]:
    """Whether f (inputs q, then others, the last one the parameter vector p) changes with each
    joint angle: f at `samples` random points of the other inputs, each at `samples` values of
    the angle; "no" when every value stays within INVARIANCE_TOL of the largest |value|. The
    two-link arm's M, B and dM/dq are invariant under a rotation of the whole arm about joint 1
    (its gravity is not); CasADi's structural depends_on cannot see it (cos(q1)^2 + sin(q1)^2
    terms of the Hessian), so the values decide."""
    rng = np.random.default_rng(0)
    n_q = f.size1_in(0)
    others = [rng.uniform(-1.0, 1.0, (samples, f.size1_in(i))) for i in range(1, f.n_in() - 1)]
    base = rng.uniform(-np.pi, np.pi, (samples, n_q))
    out = []
    for j in range(n_q):
        Q = np.repeat(base, samples, axis=0)
        Q[:, j] = np.tile(rng.uniform(-np.pi, np.pi, samples), samples)
        vals = evaluate(f, Q, *[np.repeat(o, samples, axis=0) for o in others], np.asarray(p, dtype=float))
        vals = vals.reshape(samples, samples, -1)
        spread = np.max(np.abs(vals - vals[:, :1, :]))
        out.append(bool(spread > INVARIANCE_TOL * max(float(np.max(np.abs(vals))), 1e-300)))
    return tuple(out)


def joint_axes(f: ca.Function, p: list[float], n: int) -> list[np.ndarray]:
    """The grid of the joint angles for a sup of f(q, ..., p) over q: a full turn of n points for
    each angle f depends on (joint_dependence), the single angle 0 for the others (a sup over an
    angle a function does not depend on is its value anywhere)."""
    return [turn(n) if dep else np.zeros(1) for dep in _dependence(f, tuple(float(v) for v in p))]


@lru_cache(maxsize=64)
def _dependence(f: ca.Function, p: tuple[float, ...]) -> tuple[bool, ...]:
    """joint_dependence, once per function and parameter vector (every sup of f asks)."""
    return joint_dependence(f, list(p))


@lru_cache(maxsize=64)
def _mapped(f: ca.Function, n: int, shared: tuple[int, ...]) -> ca.Function:
    """f at n points; the inputs `shared` the same at every point (passed once: a tiled copy of
    the parameter vector cost 5x the evaluation itself in the conversion to CasADi)."""
    return f if n == 1 else f.map(f"{f.name()}_{n}", "serial", n, list(shared), [])


def evaluate(f: ca.Function, *cols: np.ndarray) -> np.ndarray:
    """f at n points in one mapped call: each col an (n, k) array, or a (k,) one that is the same
    at every point; the result (n, rows, columns)."""
    n = max(c.shape[0] for c in cols if np.ndim(c) == 2)
    shared = tuple(i for i, c in enumerate(cols) if np.ndim(c) != 2)
    args = [np.asarray(c, dtype=float).T if np.ndim(c) == 2 else np.asarray(c, dtype=float) for c in cols]
    out = np.array(_mapped(f, n, shared)(*args))
    return out.reshape(f.size1_out(0), n, f.size2_out(0)).transpose(1, 0, 2)


def _batch(f: ca.Function, p: list[float], *cols: np.ndarray) -> np.ndarray:
    return evaluate(f, *cols, np.asarray(p, dtype=float))


def units(angles: np.ndarray) -> np.ndarray:
    """The unit vectors (cos a, sin a), one row per angle."""
    return np.column_stack([np.cos(angles), np.sin(angles)])


def _bilinear_norms(f: ca.Function, p: list[float], pts: np.ndarray) -> np.ndarray:
    """sup over unit y of |f(q, x, y)| (a spectral norm) at points (q1, q2, angle of x)."""
    Q, X = pts[:, :2], units(pts[:, 2])
    cols = [_batch(f, p, Q, X, e) for e in np.eye(2)]
    return np.linalg.norm(np.concatenate(cols, axis=2), ord=2, axis=(1, 2))


def min_eig_mass(p: list[float]) -> float:
    """rho_Pm = min over q of lambda_min(M_P(q))."""
    M = model_functions()["M"]
    return -sup_periodic(lambda pts: -np.linalg.eigvalsh(_batch(M, p, pts))[:, 0], joint_axes(M, p, GRID))


@lru_cache(maxsize=16)
def _model_sups(p: tuple[float, ...]) -> tuple[float, float, float, float, float]:
    """(rho_Pm, rho_m, rho_b, rho_f, rho_g1) of the model at parameter vector p: all but rho_d1,
    which comes from the trajectory (the cache serves every case of one plant)."""
    fn = model_functions()
    pl = list(p)
    rho_Pm = min_eig_mass(pl)
    rho_m = sup_periodic(lambda pts: np.linalg.eigvalsh(_batch(fn["M"], pl, pts))[:, -1],
                         joint_axes(fn["M"], pl, GRID)) / rho_Pm
    direction = [np.linspace(0.0, np.pi, ANGLE_GRID)]
    # sup over unit y of |B(q, x) y|, |f(q, a, b)| over unit b: spectral norms of the matrices
    rho_b = sup_periodic(lambda pts: _bilinear_norms(fn["Bxy"], pl, pts),
                         joint_axes(fn["Bxy"], pl, GRID // 4) + direction) / rho_Pm
    rho_f = sup_periodic(lambda pts: _bilinear_norms(fn["f"], pl, pts), joint_axes(fn["f"], pl, GRID // 4) + direction) / rho_Pm
    rho_g1 = sup_periodic(lambda pts: np.linalg.norm(_batch(fn["dg"], pl, pts), ord=2, axis=(1, 2)),
                          joint_axes(fn["dg"], pl, GRID)) / rho_Pm
    return rho_Pm, rho_m, rho_b, rho_f, rho_g1


def bound_constants(plant: dict[str, float], rho_d1: float) -> BoundConstants:
    """eps_q and the rho's for the true plant `plant` (FMU parameter names) and a trajectory
    whose speed never exceeds rho_d1."""
    rho_Pm, rho_m, rho_b, rho_f, rho_g1 = _model_sups(tuple(float(v) for v in model.param_vector(plant)))
    rho_q4 = float(np.sqrt(rho_m + rho_g1 + rho_f * rho_d1))      # (26)
    eps_q = 3 * rho_m + rho_f + 4 * rho_b * rho_d1 + 5 + rho_q4**2  # (34), first line
    return BoundConstants(rho_Pm=rho_Pm, rho_m=rho_m, rho_b=rho_b, rho_f=rho_f, rho_g1=rho_g1,
                          rho_d1=float(rho_d1), rho_q4=rho_q4, eps_q=float(eps_q))


def initial_lyapunov(plant: dict[str, float], q0: np.ndarray, q_tilde0: np.ndarray,
                     consts: BoundConstants, q_d_dot0: np.ndarray = (0.0, 0.0), beta: float = 1.0) -> float:
    """V(0) of (41)-(42); see the module docstring for which terms vanish. With a reference
    that does not start at rest, s(0) = q_tilde(0) - q_d_dot(0)/beta (8) and
    s_tilde(0) = -q_d_dot(0)/beta (s_hat(0) = q_tilde(0) still)."""
    p = model.param_vector(plant)
    M = np.array(model_functions()["M"](q0, p)) / consts.rho_Pm
    L = np.diag([plant["L[1]"], plant["L[2]"]])
    qt = np.asarray(q_tilde0, dtype=float)
    s0 = qt - np.asarray(q_d_dot0, dtype=float) / beta
    st0 = s0 - qt
    return float(s0 @ M @ s0 + st0 @ M @ st0 + consts.eps_q * qt @ qt + qt @ L @ qt)


def bound_curve(t: np.ndarray, beta: float, eps_q: float, V0: float, delta: float) -> np.ndarray:
    """Right-hand side of (40)."""
    return np.exp(-beta * np.asarray(t) / 2.0) * V0 / eps_q + delta / (eps_q * beta)


def smallest_delta(t: np.ndarray, q_tilde_norm: np.ndarray, beta: float, eps_q: float, V0: float) -> float:
    """The smallest delta >= 0 for which (40) holds at every given time."""
    excess = eps_q * np.asarray(q_tilde_norm) ** 2 - np.exp(-beta * np.asarray(t) / 2.0) * V0
    return float(beta * max(0.0, float(np.max(excess))))
