"""Theorem 2's hypotheses (35)-(38): every constant they use, and every inequality, under every
plausible reading of the machine-read text (docs/harness.md, "Theorem 2's hypotheses").

The model is the NORMALISED true plant (3): M = M_P / rho_Pm, K_N = K_PN / rho_Pm,
g = (g_P - g_P(q(0))) / rho_Pm; the controller's nominal model is normalised the same way with
its own rho_Pm_hat (K_N_hat = K_PN_hat / rho_Pm_hat, g_hat likewise). L, R, K_e are not
normalised in (3). The constants (bars dropped):

- rho_kk (upper, lower)  eigenvalue bounds of K_N K_N_hat^-1                          (A1)
- rho_m                  sup lambda_max(M)  (the lower bound is 1 by (3))             (P3)
- rho_m1                 sup ||M_dot|| / ||q_dot|| = sup_{|x|=1} ||sum_k dM/dq_k x_k|| (P5)
- rho_b, rho_f           P1, P6 (harness/bound.py)
- rho_g1                 sup ||dg/dq||                                                 (P5)
- rho_gg, rho_gg1        sup ||dg_hat/dq||, sup ||dg/dq - K_N K_N_hat^-1 dg_hat/dq||   (A2)
- rho_r, rho_l, rho_ke   ||R|| (or ||R - R_hat||, A1), ||L||, ||K_e||                  (P5)
- rho_d1, rho_d2         sup ||q_d_dot||, sup ||q_d_ddot|| over [0, T]                 (A3)
- rho_qd, rho_Id         bounds of ||h_qd(t)||, ||h_Id(t)|| of (19), (22)             (23)
- rho_q1..4, rho_I1      (26); eps_q, rho_wI1, rho_vs1..6                             (34)

Readings (`Reading`): where the text is ambiguous every plausible reading is evaluated; the
check decides on DEFAULT (the one the proof's derivation needs), the design satisfies all.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache
from typing import Any, Callable, Iterable

import casadi as ca
import numpy as np

from harness.paper import bound
from fmu_src.model import rled as model

N_T = 20001        # time points over [0, T] for the trajectory's sups
BLOCK_TIME = 20.0  # lowpass(): the longest time summed in one closed form (e^20 ~ 5e8)

# the design parameters of (35)-(38) and the bound rho_l of (29), by controller FMU name
GAINS: tuple[str, ...] = ("gamma_0", *[f"gamma_s{i}" for i in range(1, 5)],
                          *[f"gamma_e{i}" for i in range(1, 6)], *[f"gamma_I{i}" for i in range(1, 6)], "rho_l")


# ------------------------------------------------------------------------------------ readings

@dataclass(frozen=True)
class Reading:
    """One reading of the ambiguous symbols (each axis: the printed text or the derivation).

    r:        rho_r in (37), (70), (26), and the K_e of h_Id (22): "P5" ||R||, ||K_e||;
              "A1" ||R - R_hat||, ||K_e - K_e_hat|| (the derivation of (20)-(22) has R_tilde)
    g_h:      the gravity Jacobian in h (11), h_qd (12) and rho_q4 (26): "P5" rho_g1 (as (26)
              prints); "A2" rho_gg1 (dg/dq - K_N K_N_hat^-1 dg_hat/dq, what (11) subtracts)
    g_I:      the gravity Jacobian in omega_Is (21), h_Ig, h_Id (22), rho_wI1 (34), rho_I1 (26):
              "P5" rho_g1 (as (34), (26) print); "A2" rho_gg (dg_hat/dq, as (21), (22) have)
    formulas: rho_vs1 (34) and gamma_I5 (37) "printed", or "appendix": as (68)-(71) give them
              ((rho_m1^2 for rho_m1 in rho_vs1; 3 rho_wI1^2 + rho_I1^2 + 2 rho_Id^2 / rho_qd)
    norm:     the matrix norm of dg/dq and M_dot: "2" (induced) or "F" (Frobenius)
    """

    r: str = "A1"
    g_h: str = "A2"
    g_I: str = "A2"
    formulas: str = "appendix"
    norm: str = "2"

    def label(self, axes: Iterable[str] | None = None) -> str:
        names = [f.name for f in fields(self)] if axes is None else list(axes)
        return ", ".join(f"{a}={getattr(self, a)}" for a in names) or "every reading"


AXES: dict[str, tuple[str, str]] = {"r": ("P5", "A1"), "g_h": ("P5", "A2"), "g_I": ("P5", "A2"),
                                    "formulas": ("printed", "appendix"), "norm": ("2", "F")}
DEFAULT = Reading()
PRINTED = Reading(r="P5", g_h="P5", g_I="P5", formulas="printed", norm="2")


def all_readings() -> list[Reading]:
    return [Reading(**dict(zip(AXES, combo))) for combo in itertools.product(*AXES.values())]


# ------------------------------------------------------------------------- model's constants

@dataclass(frozen=True)
class ModelBounds:
    """The constants of the true and nominal models (no trajectory, no reading)."""

    rho_Pm: float
    rho_Pm_hat: float
    rho_kk_upper: float
    rho_kk_lower: float
    rho_m: float
    rho_b: float
    rho_f: float
    rho_m1: dict[str, float]     # by norm "2", "F"
    rho_g1: dict[str, float]
    rho_gg: dict[str, float]
    rho_gg1: dict[str, float]
    rho_l: float                 # ||L||
    rho_r: dict[str, float]      # "P5" ||R||, "A1" ||R - R_hat||
    rho_ke: dict[str, float]     # "P5" ||K_e||, "A1" ||K_e - K_e_hat||
    K_N_hat_norm: float          # ||K_N_hat||


def nominal_vector(controller: dict[str, float]) -> list[float]:
    """The nominal plant's parameter vector from the controller's *_hat parameters."""
    def hat(name: str) -> str:
        return name.replace("[", "_hat[") if "[" in name else f"{name}_hat"
    return [float(controller[hat(n)]) for n in model.PARAM_NAMES]


@lru_cache(maxsize=1)
def _functions() -> dict[str, ca.Function]:
    s = model.make_symbols()
    M = model.mass_matrix(s)
    x = ca.SX.sym("x", model.N_Q)
    Mdot = ca.horzcat(*[ca.jacobian(M[:, j], s.q) @ x for j in range(model.N_Q)])  # sum_k dM/dq_k x_k
    return {"dg": ca.Function("dg", [s.q, s.p], [ca.jacobian(model.gravity(s), s.q)]),
            "Mdot": ca.Function("Mdot", [s.q, x, s.p], [Mdot])}


def matrix_norm(A: np.ndarray, norm: str) -> np.ndarray:
    """||A|| of a stack of matrices (n, r, c): induced 2-norm or Frobenius."""
    return np.linalg.norm(A, ord=2 if norm == "2" else "fro", axis=(1, 2))


def _diag(d: dict[str, float], base: str) -> np.ndarray:
    return np.array([float(d[f"{base}[1]"]), float(d[f"{base}[2]"])])




def _difference(g: tuple[np.ndarray, np.ndarray], c: np.ndarray) -> np.ndarray:
    """dg/dq - K_N K_N_hat^-1 dg_hat/dq at each point (the matrix of rho_gg1, (A2))."""
    return g[0] - c[None, :, None] * g[1]


def _by_points(f: Callable[[np.ndarray], Any]) -> Callable[[np.ndarray], Any]:
    """f memoised on the points it is given: the sups of one matrix function in both norms (and
    dg/dq's three) start from the same grid, evaluated once."""
    seen: dict[tuple[tuple[int, ...], bytes], Any] = {}

    def g(pts: np.ndarray) -> Any:
        key = (pts.shape, np.ascontiguousarray(pts).tobytes())
        if key not in seen:
            seen[key] = f(pts)
        return seen[key]
    return g


@lru_cache(maxsize=16)
def _model_bounds(p: tuple[float, ...], p_hat: tuple[float, ...]) -> ModelBounds:
    fn = _functions()
    P = dict(zip(model.PARAM_NAMES, p))
    Ph = dict(zip(model.PARAM_NAMES, p_hat))
    bc = bound.bound_constants(P, 0.0)               # rho_Pm, rho_m, rho_b, rho_f (P1, P3, P6)
    rho_Pm, rho_Pm_hat = bc.rho_Pm, bound.min_eig_mass(list(p_hat))
    K_N, K_N_hat = _diag(P, "K_PN") / rho_Pm, _diag(Ph, "K_PN") / rho_Pm_hat
    kk = np.linalg.eigvalsh(np.diag(K_N / K_N_hat))  # (A1): x^T K_N K_N_hat^-1 x, diagonal
    c = K_N / K_N_hat

    @_by_points
    def dg(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return bound.evaluate(fn["dg"], q, np.array(p)) / rho_Pm, bound.evaluate(fn["dg"], q, np.array(p_hat)) / rho_Pm_hat

    @_by_points
    def m_dot(z: np.ndarray) -> np.ndarray:
        return bound.evaluate(fn["Mdot"], z[:, :2], bound.units(z[:, 2]), np.array(p))

    sups: dict[str, dict[str, float]] = {"rho_m1": {}, "rho_g1": {}, "rho_gg": {}, "rho_gg1": {}}
    joints = bound.joint_axes(fn["dg"], list(p), bound.GRID)
    for nm in ("2", "F"):
        sups["rho_g1"][nm] = bound.sup_periodic(lambda q: matrix_norm(dg(q)[0], nm), joints)      # (P5)
        sups["rho_gg"][nm] = bound.sup_periodic(lambda q: matrix_norm(dg(q)[1], nm), joints)      # (A2)
        sups["rho_gg1"][nm] = bound.sup_periodic(                                  # (A2)
            lambda q: matrix_norm(_difference(dg(q), c), nm), joints)
        sups["rho_m1"][nm] = bound.sup_periodic(                                   # (P5)
            lambda z: matrix_norm(m_dot(z), nm) / rho_Pm,
            bound.joint_axes(fn["Mdot"], list(p), bound.GRID // 4) + [np.linspace(0.0, np.pi, bound.ANGLE_GRID)])
    R, R_hat = _diag(P, "R"), _diag(Ph, "R")
    Ke, Ke_hat = _diag(P, "K_e"), _diag(Ph, "K_e")
    return ModelBounds(
        rho_Pm=rho_Pm, rho_Pm_hat=rho_Pm_hat, rho_kk_upper=float(kk[-1]), rho_kk_lower=float(kk[0]),
        rho_m=bc.rho_m, rho_b=bc.rho_b, rho_f=bc.rho_f, **sups,
        rho_l=float(np.max(np.abs(_diag(P, "L")))),                       # diagonal: ||L|| = max |L_i|
        rho_r={"P5": float(np.max(np.abs(R))), "A1": float(np.max(np.abs(R - R_hat)))},
        rho_ke={"P5": float(np.max(np.abs(Ke))), "A1": float(np.max(np.abs(Ke - Ke_hat)))},
        K_N_hat_norm=float(np.max(np.abs(K_N_hat))))


def model_bounds(plant: dict[str, float], controller: dict[str, float]) -> ModelBounds:
    """The model's constants for the true plant (plant FMU names) and the controller's nominal
    model (controller FMU names, *_hat)."""
    return _model_bounds(tuple(model.param_vector(plant)), tuple(nominal_vector(controller)))


# ------------------------------------------------------------------------- the trajectory

@dataclass(frozen=True)
class TrajectoryTerms:
    """||q_d_dot(t)||, ||q_d_ddot(t) - q_d_dot(t)|| on a grid of [0, T], and e * ||q_d_dot||."""

    t: np.ndarray
    speed: np.ndarray        # ||q_d_dot(t)||
    accel: np.ndarray        # ||q_d_ddot(t)||
    accel_minus: np.ndarray  # ||q_d_ddot(t) - q_d_dot(t)|| (omega_sd of (12))
    q_d_dot0: np.ndarray

    @property
    def rho_d1(self) -> float:  # (A3)
        return float(self.speed.max())

    @property
    def rho_d2(self) -> float:  # (A3)
        return float(self.accel.max())


def lowpass(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """y(t) = int_0^t e^-(t - tau) x(tau) dtau, exact for x linear between the points of a
    uniform grid t: y[k] = e^-d y[k-1] + c[k], c[k] = b x[k] + a x[k-1], y[0] = 0. The recursion is
    summed in closed form, y[k] = e^(-t_k) sum_{j<=k} e^(t_j) c[j] (scipy's lfilter without
    importing scipy.signal, a second or more at every start), in blocks of at most BLOCK_TIME of
    time (e^(t_j) stays below e^BLOCK_TIME; each block starts from the last y of the one before)."""
    x = np.asarray(x, dtype=float)
    d = float(t[1] - t[0])
    b = (d + math.expm1(-d)) / d         # int_0^d (tau/d) e^(tau - d) dtau
    a = -math.expm1(-d) - b
    c = np.zeros_like(x)
    c[1:] = b * x[1:] + a * x[:-1]
    y = np.empty_like(x)
    y[0] = 0.0
    n = max(1, int(BLOCK_TIME / d))
    for k0 in range(1, len(x), n):
        k = np.arange(1, min(n, len(x) - k0) + 1, dtype=float)   # steps into the block
        grow = np.exp(k * d)                                      # e^-k
        y[k0:k0 + len(k)] = (np.cumsum(c[k0:k0 + len(k)] * grow) + y[k0 - 1]) / grow
    return y


def trajectory_terms(traj: Any, T: float, n: int = N_T) -> TrajectoryTerms:
    """The reference's terms on n points over [0, T]; q_d_ddot by second-order differences."""
    t = np.linspace(0.0, float(T), n)
    _, qdd = traj.evaluate(t)
    acc = np.gradient(qdd, t, axis=0, edge_order=2)
    return TrajectoryTerms(t=t, speed=np.linalg.norm(qdd, axis=1), accel=np.linalg.norm(acc, axis=1),
                           accel_minus=np.linalg.norm(acc - qdd, axis=1), q_d_dot0=np.asarray(qdd[0]))


# ---------------------------------------------------------------------- every constant, per reading

@dataclass(frozen=True)
class Constants:
    """Every constant (35)-(38) use, for one reading."""

    reading: Reading
    rho_kk_upper: float
    rho_kk_lower: float
    rho_m: float
    rho_m1: float
    rho_b: float
    rho_f: float
    rho_g1: float      # P5's, in the chosen norm
    rho_gg: float      # A2's
    rho_gg1: float     # A2's
    rho_gh: float      # the gravity Jacobian bound of h (11), (12), (26) under this reading
    rho_gI: float      # the one of (21), (22), (26), (34) under this reading
    rho_r: float
    rho_l: float
    rho_ke: float      # ||K_e|| (P5): omega_Is (21), rho_wI1, rho_I1
    rho_ke_Id: float   # the K_e of h_Id (22) under this reading
    K_N_hat_norm: float
    rho_d1: float
    rho_d2: float
    rho_qd: float
    rho_Id: float
    rho_q1: float
    rho_q2: float
    rho_q3: float
    rho_q4: float
    eps_q: float
    rho_wI1: float
    rho_I1: float
    rho_vs1: float
    rho_vs2: float
    rho_vs3: float
    rho_vs4: float
    rho_vs5: float
    rho_vs6: float

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["reading"] = self.reading.label()
        return d


def rho_qd_bound(mb: ModelBounds, tr: TrajectoryTerms, rho_gh: float) -> float:
    """(23): sup_t ||h_qd(t)||, h_qd = omega_sd + e * omega_hd (19), bounded for ANY q(t) by
    ||omega_sd|| <= rho_m ||q_d_ddot - q_d_dot|| + rho_b ||q_d_dot||^2 (g_hat(q(0)) = 0 by (3)),
    ||omega_hd|| <= rho_m ||q_d_dot|| + rho_f ||q_d_dot||^2 / 2 + rho_gh ||q_d_dot||   (12)."""
    w_sd = mb.rho_m * tr.accel_minus + mb.rho_b * tr.speed**2
    w_hd = mb.rho_m * tr.speed + 0.5 * mb.rho_f * tr.speed**2 + rho_gh * tr.speed
    return float(np.max(w_sd + lowpass(tr.t, w_hd)))


def rho_Id_bound(mb: ModelBounds, tr: TrajectoryTerms, rho_ke_Id: float, rho_gI: float, rho_r: float) -> float:
    """(23): sup_t ||h_Id(t)|| of (22), for any q(t) (g_hat(q(0)) = 0 by (3)):
    ||K_N_hat|| rho_ke (|q_d_dot| + e*|q_d_dot|) + rho_l rho_gI |q_d_dot| + (rho_l + rho_r) rho_gI e*|q_d_dot|."""
    e_speed = lowpass(tr.t, tr.speed)
    h = (mb.K_N_hat_norm * rho_ke_Id * (tr.speed + e_speed) + mb.rho_l * rho_gI * tr.speed
         + (mb.rho_l + rho_r) * rho_gI * e_speed)
    return float(np.max(h))


def constants(mb: ModelBounds, tr: TrajectoryTerms, rd: Reading = DEFAULT) -> Constants:
    nm = rd.norm
    rho_m, rho_b, rho_f = mb.rho_m, mb.rho_b, mb.rho_f
    rho_m1 = mb.rho_m1[nm]
    rho_gh = mb.rho_g1[nm] if rd.g_h == "P5" else mb.rho_gg1[nm]
    rho_gI = mb.rho_g1[nm] if rd.g_I == "P5" else mb.rho_gg[nm]
    rho_r, rho_ke_Id = mb.rho_r[rd.r], mb.rho_ke[rd.r]
    rho_ke, rho_l, d1 = mb.rho_ke["P5"], mb.rho_l, tr.rho_d1
    rho_qd = rho_qd_bound(mb, tr, rho_gh)
    rho_Id = rho_Id_bound(mb, tr, rho_ke_Id, rho_gI, rho_r)
    rho_q4 = math.sqrt(rho_m + rho_gh + rho_f * d1)                       # (26)
    eps_q = 3 * rho_m + rho_f + 4 * rho_b * d1 + 5 + rho_q4**2            # (34), first line
    rho_q1, rho_q2, rho_q3 = math.sqrt(rho_f), math.sqrt(2 * rho_f / eps_q), math.sqrt(rho_f / eps_q)  # (26)
    rho_wI1 = mb.K_N_hat_norm * rho_ke + rho_gI * rho_l                   # (34)
    rho_I1 = (rho_l + rho_r) * rho_gI + mb.K_N_hat_norm * rho_ke          # (26)
    if rd.formulas == "printed":                                           # (34) as printed
        vs1 = (((rho_m1 + 2 * rho_b)**2 + rho_m1 + 2 * rho_b**2) / 4
               + ((rho_m1 + 4 * rho_b)**2 + 32 * rho_b**2 + 2 * rho_b**2 / eps_q**2) / (8 * eps_q)) * rho_qd
    else:                                                                  # (68), (69)
        vs1 = (((rho_m1 + 2 * rho_b)**2 + rho_m1**2 + 2 * rho_b**2) / 4
               + ((rho_m1 + 4 * rho_b)**2 + 32 * rho_b**2) / (8 * eps_q) + 2 * rho_b**2 / eps_q**2) * rho_qd
    vs2 = (rho_q1 + rho_q2 + rho_q3) * rho_qd / 2                          # (34)
    vs3 = 3 * rho_m
    vs4 = rho_m1 * d1 + 3 * rho_m + 8 * rho_b * d1 + 4 * rho_q4**2 + 2 * rho_qd
    vs5 = (rho_m1**2 / (4 * eps_q) + 2 * rho_b**2 / eps_q**2) * rho_qd
    vs6 = rho_m1 * d1 + 4 * rho_b * d1 + 4 * rho_q4**2 + 2 * rho_qd
    return Constants(
        reading=rd, rho_kk_upper=mb.rho_kk_upper, rho_kk_lower=mb.rho_kk_lower, rho_m=rho_m, rho_m1=rho_m1,
        rho_b=rho_b, rho_f=rho_f, rho_g1=mb.rho_g1[nm], rho_gg=mb.rho_gg[nm], rho_gg1=mb.rho_gg1[nm],
        rho_gh=rho_gh, rho_gI=rho_gI, rho_r=rho_r, rho_l=rho_l, rho_ke=rho_ke, rho_ke_Id=rho_ke_Id,
        K_N_hat_norm=mb.K_N_hat_norm, rho_d1=d1, rho_d2=tr.rho_d2, rho_qd=rho_qd, rho_Id=rho_Id,
        rho_q1=rho_q1, rho_q2=rho_q2, rho_q3=rho_q3, rho_q4=rho_q4, eps_q=eps_q, rho_wI1=rho_wI1,
        rho_I1=rho_I1, rho_vs1=vs1, rho_vs2=vs2, rho_vs3=vs3, rho_vs4=vs4, rho_vs5=vs5, rho_vs6=vs6)


# ------------------------------------------------------------------------------ the inequalities

def requirements(c: Constants) -> list[tuple[str, str, float]]:
    """(eq, gain, required value) of (35)-(37), and the bound rho_l of (29)."""
    lo, up = c.rho_kk_lower, c.rho_kk_upper
    if c.reading.formulas == "printed":
        gI5 = 3 * c.rho_wI1 + c.rho_I1**2 + 2 * c.rho_I1**2 / c.rho_qd                 # (37) as printed
    else:
        gI5 = 3 * c.rho_wI1**2 + c.rho_I1**2 + 2 * c.rho_Id**2 / c.rho_qd              # (44), (71)
    return [
        ("(35)", "gamma_s1", c.rho_vs1 / lo),
        ("(35)", "gamma_s2", c.rho_vs2 / lo),
        ("(35)", "gamma_s3", (c.rho_vs3 + c.rho_f + c.eps_q + 0.5 * c.rho_m) / lo),
        ("(35)", "gamma_s4", (5 + c.rho_vs4) / lo),
        ("(36)", "gamma_e1", 1 + 2 * up),
        ("(36)", "gamma_e2", c.rho_vs5),
        ("(36)", "gamma_e3", c.rho_vs2),
        ("(36)", "gamma_e4", 0.5 * c.rho_m),
        ("(36)", "gamma_e5", c.rho_vs6 + 1),
        ("(37)", "gamma_I1", up**2 / (2 * lo) + up**2 / 2),
        ("(37)", "gamma_I2", c.rho_l**2 / 2),
        ("(37)", "gamma_I3", 3 * c.rho_l**2),
        ("(37)", "gamma_I4", 1.5 * (c.rho_r + c.rho_l)**2 + 1.5 * c.rho_l**2 + c.rho_r**2 / 2),
        ("(37)", "gamma_I5", gI5),
        ("(29)", "rho_l", c.rho_l),
    ]


def gamma0_required(c: Constants, q_tilde0: np.ndarray, q_d_dot0: np.ndarray) -> float:
    """(38), with q_tilde_dot(0) = q_dot(0) - q_d_dot(0) = -q_d_dot(0) and g_hat(q(0)) = 0 (3)."""
    e0 = float(np.linalg.norm(q_tilde0))
    e1 = float(np.linalg.norm(q_d_dot0))
    g0 = 0.0
    return 2 / c.rho_qd * (c.rho_m * (e0 + e1 / 2)**2 + c.rho_m / 4 * e1**2 + c.eps_q * e0**2
                           + c.rho_l * (e0 + c.rho_kk_lower / 10 * g0)**2)


def effective_rho_l(controller: dict[str, float]) -> float:
    """The rho_l the controller puts in gamma_I (29): its parameter, or ||L_hat|| when it is 0."""
    v = float(controller.get("rho_l", 0.0))
    return v if v > 0 else max(float(controller["L_hat[1]"]), float(controller["L_hat[2]"]))


def gain_value(controller: dict[str, float], gain: str) -> float:
    return effective_rho_l(controller) if gain == "rho_l" else float(controller[gain])


def _relevant_axes(values: dict[Reading, float]) -> list[str]:
    """The axes that change this value somewhere."""
    out = []
    for ax, opts in AXES.items():
        if any(values[r] != values[_neighbour(r, ax, o)] for r in values for o in opts):
            out.append(ax)
    return out


@lru_cache(maxsize=None)
def _neighbour(rd: Reading, axis: str, option: str) -> Reading:
    """rd with one axis changed (dataclasses.replace made most of a hypothesis check's time)."""
    return replace(rd, **{axis: option})


def _rows_for(eq: str, gain: str, value: float, req: dict[Reading, float], extra: dict[str, Any]) -> list[dict[str, Any]]:
    axes = _relevant_axes(req)
    seen: dict[tuple[str, ...], dict[str, Any]] = {}
    for rd, r in req.items():
        key = tuple(getattr(rd, a) for a in axes)
        if key in seen:
            continue
        margin = value / r - 1 if r > 0 else math.inf
        is_default = all(getattr(rd, a) == getattr(DEFAULT, a) for a in axes)
        seen[key] = {"eq": eq, "gain": gain, **extra, "value": value, "required": r, "margin": margin,
                     "holds": bool(value >= r), "reading": rd.label(axes), "default": is_default}
    return sorted(seen.values(), key=lambda row: not row["default"])


def all_constants(plant: dict[str, float], controller: dict[str, float], traj: Any, T: float) -> dict[Reading, Constants]:
    mb = model_bounds(plant, controller)
    tr = trajectory_terms(traj, T)
    return {rd: constants(mb, tr, rd) for rd in all_readings()}


def hypothesis_rows(consts: dict[Reading, Constants], controller: dict[str, float],
                    initial_errors: list[tuple[str, np.ndarray, np.ndarray]]) -> list[dict[str, Any]]:
    """One row per inequality of (35)-(37) (and (29)'s rho_l) and per distinct reading, then (38)
    per initial error (name, q_tilde(0) [rad], q_d_dot(0))."""
    reqs = {rd: requirements(c) for rd, c in consts.items()}
    rows: list[dict[str, Any]] = []
    first = next(iter(reqs.values()))
    for j, (eq, gain, _) in enumerate(first):
        rows += _rows_for(eq, gain, gain_value(controller, gain), {rd: r[j][2] for rd, r in reqs.items()}, {})
    for name, qt0, qdd0 in initial_errors:
        req = {rd: gamma0_required(c, qt0, qdd0) for rd, c in consts.items()}
        rows += _rows_for("(38)", "gamma_0", float(controller["gamma_0"]), req, {"case": name})
    return rows


def required_max(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Per gain: the largest requirement over every reading (and every initial error)."""
    out: dict[str, float] = {}
    for r in rows:
        out[r["gain"]] = max(out.get(r["gain"], 0.0), r["required"])
    return out


def verdict(rows: list[dict[str, Any]]) -> tuple[bool, bool]:
    """(holds under the default reading, holds under every reading)."""
    return all(r["holds"] for r in rows if r["default"]), all(r["holds"] for r in rows)


def summary_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One line per gain (and per case for (38)): the default reading and the range over all."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for r in rows:
        key = (r["gain"], r.get("case", ""))
        s = out.setdefault(key, {"eq": r["eq"], "gain": r["gain"] + (f" ({r['case']})" if r.get("case") else ""),
                                 "value": r["value"], "required (default)": math.nan,
                                 "required (min..max over readings)": [math.inf, 0.0],
                                 "holds (default)": True, "holds (every reading)": True, "failing readings": []})
        if r["default"]:
            s["required (default)"] = r["required"]
            s["holds (default)"] = r["holds"]
        lo, hi = s["required (min..max over readings)"]
        s["required (min..max over readings)"] = [min(lo, r["required"]), max(hi, r["required"])]
        s.setdefault("readings", []).append(r["reading"])
        if not r["holds"]:
            s["holds (every reading)"] = False
            s["failing readings"].append(r["reading"])
    for s in out.values():
        s["failing readings"] = readings_text(s.pop("readings"), s["failing readings"])
    return list(out.values())


def readings_text(every: list[str], failing: list[str]) -> str:
    """The failing readings of a gain in a few words: "none", "every reading", the failing ones,
    or, when most fail, the ones that hold (32 labels in one table cell were unreadable)."""
    if not failing:
        return "none"
    holding = [r for r in every if r not in failing]
    if not holding:
        return "every reading"
    if len(failing) > len(holding):
        return f"{len(failing)} of {len(every)}: all but " + "; ".join(holding)
    return "; ".join(failing)


# ------------------------------------------------------------------------- on a results folder

def _key(case: Any) -> tuple:
    cp = case.controller_parameters
    return (tuple(model.param_vector(case.plant_parameters)), tuple(nominal_vector(cp)),
            tuple(gain_value(cp, g) for g in GAINS), json_key(case.trajectory), float(case.T))


def json_key(d: Any) -> str:
    import json
    return json.dumps(d, sort_keys=True, default=str)


def results_rows(results: Any) -> list[dict[str, Any]]:
    """The rows of every case of a results folder: (35)-(37) once per distinct design (plant,
    nominal model, gains, reference, T: beta plays no part), (38) once per initial error."""
    designs: dict[tuple, list] = {}
    for c in results.cases:
        designs.setdefault(_key(c), []).append(c)
    rows: list[dict[str, Any]] = []
    for cases in designs.values():
        c0 = cases[0]
        consts = all_constants(c0.plant_parameters, c0.controller_parameters, c0.reference(), c0.T)
        groups: dict[str, Any] = {}
        for c in cases:
            groups.setdefault(c.group or c.name, c)
        errors = [(g, np.radians(np.asarray(c.q_tilde0_deg, dtype=float)),
                   np.array([float(c.data["q_d_dot[1]"][0]), float(c.data["q_d_dot[2]"][0])]))
                  for g, c in groups.items()]
        got = hypothesis_rows(consts, c0.controller_parameters, errors)
        if len(designs) > 1:
            for r in got:
                r["cases"] = [c.name for c in cases]
        rows += got
    return rows


def describe(rows: list[dict[str, Any]]) -> str:
    """One line: the verdict under the default reading, and what fails under which reading."""
    ok_default, ok_all = verdict(rows)
    fail_d = [f"{r['gain']}{' (' + r['case'] + ')' if r.get('case') else ''} = {r['value']:.4g} < {r['required']:.4g}"
              for r in rows if r["default"] and not r["holds"]]
    fail_any = sorted({r["gain"] for r in rows if not r["holds"]})
    head = (f"hold under the default reading ({DEFAULT.label()})" if ok_default else
            f"fail under the default reading ({DEFAULT.label()}): " + ", ".join(fail_d))
    tail = "; hold under every reading" if ok_all else "; fail under some reading: " + ", ".join(fail_any)
    return head + tail + " (rows: every inequality under every reading)"
