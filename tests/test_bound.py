"""The constants of the bound (40) (harness/paper/bound.py) against an independent computation.

The rho's are recomputed here from the textbook two-link formulas (tests/textbook.py), partly in
closed form: for this arm M depends on q2 only through cos q2, dM/dq2 = -sin q2 [[2h, h], [h, 0]]
with h = m2 l1 lc2 + m_e l1 l2, so rho_f = (1 + sqrt 2) h / rho_Pm exactly.
"""
from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np
import pytest

from fmu_src.model import rled as model
from harness.paper import bound
from textbook import PAPER_TRUE, TextbookArm

RHO_D1 = 0.3632


@pytest.fixture(scope="module")
def consts() -> bound.BoundConstants:
    return bound.bound_constants(PAPER_TRUE, RHO_D1)


def _grid(n: int) -> np.ndarray:
    # contains 0 and pi, where the extrema of a function of cos q2 sit
    return np.linspace(-math.pi, math.pi, n)


def _coupling() -> float:
    p = PAPER_TRUE
    return p["m2"] * p["l1"] * p["lc2"] + p["m_e"] * p["l1"] * p["l2"]


def test_rho_Pm_and_rho_m_are_the_extreme_eigenvalues(consts: bound.BoundConstants) -> None:
    lo, hi = _textbook_mass_eigs()
    assert consts.rho_Pm == pytest.approx(lo, rel=1e-10)
    assert consts.rho_m == pytest.approx(hi / lo, rel=1e-10)
    assert consts.rho_m > 1.0  # P3 with rho_m (lower) = 1 after the normalisation (3)


def test_rho_f_in_closed_form(consts: bound.BoundConstants) -> None:
    assert consts.rho_f == pytest.approx((1 + math.sqrt(2)) * _coupling() / consts.rho_Pm, rel=1e-8)


@lru_cache(maxsize=1)
def _textbook_mass_eigs() -> tuple[float, float]:
    """(min, max) eigenvalue of the textbook M_P over q2."""
    arm = TextbookArm(PAPER_TRUE)
    eig = np.array([np.linalg.eigvalsh(arm.mass(np.array([0.0, q2]))) for q2 in _grid(2001)])
    return float(eig[:, 0].min()), float(eig[:, 1].max())


@lru_cache(maxsize=1)
def _textbook_coriolis_sup() -> float:
    """max over a grid of q2 and unit x of |C(q, x)|_2 for the textbook arm (un-normalised); C is
    linear in x, so C(q, x) = cos(a) C(q, e1) + sin(a) C(q, e2) for x at angle a."""
    arm = TextbookArm(PAPER_TRUE)
    a = np.linspace(0.0, math.pi, 181)[:, None, None]
    best = 0.0
    for q2 in _grid(181):
        q = np.array([0.0, q2])
        C = np.cos(a) * arm.coriolis(q, np.array([1.0, 0.0])) + np.sin(a) * arm.coriolis(q, np.array([0.0, 1.0]))
        best = max(best, float(np.linalg.norm(C, 2, axis=(1, 2)).max()))  # B(q, x) y = C y: sup over unit y
    return best


@lru_cache(maxsize=1)
def _textbook_gravity_jacobian_sup() -> float:
    p = PAPER_TRUE
    a1 = (p["m1"] * p["lc1"] + (p["m2"] + p["m_e"]) * p["l1"]) * p["g"]
    a2 = (p["m2"] * p["lc2"] + p["m_e"] * p["l2"]) * p["g"]
    q1, q2 = np.meshgrid(_grid(361), _grid(361), indexing="ij")
    s1, s12 = np.sin(q1).ravel(), np.sin(q1 + q2).ravel()
    dg = np.empty((s1.size, 2, 2))
    dg[:, 0, 0], dg[:, 0, 1], dg[:, 1, 0], dg[:, 1, 1] = -a1 * s1 - a2 * s12, -a2 * s12, -a2 * s12, -a2 * s12
    return float(np.linalg.norm(dg, 2, axis=(1, 2)).max())


def test_rho_b_is_the_sup_of_the_coriolis_bilinear_form(consts: bound.BoundConstants) -> None:
    best = _textbook_coriolis_sup()
    # a sup: never below a grid value, and the grid comes close to it
    assert consts.rho_b * consts.rho_Pm >= best * (1 - 1e-12)
    assert consts.rho_b * consts.rho_Pm == pytest.approx(best, rel=1e-3)


def test_rho_g1_is_the_sup_of_the_gravity_jacobian(consts: bound.BoundConstants) -> None:
    best = _textbook_gravity_jacobian_sup()
    assert consts.rho_g1 * consts.rho_Pm >= best * (1 - 1e-12)
    assert consts.rho_g1 * consts.rho_Pm == pytest.approx(best, rel=1e-4)


def test_eps_q_from_the_textbook_rhos(consts: bound.BoundConstants) -> None:
    """eps_q of (34), first line, with rho_q4^2 of (26), from rho's computed here from the textbook
    arm (dense grids and the closed form of rho_f), not from harness/paper/bound.py's."""
    lo, hi = _textbook_mass_eigs()
    rho_m, rho_f = hi / lo, (1 + math.sqrt(2)) * _coupling() / lo
    rho_b, rho_g1 = _textbook_coriolis_sup() / lo, _textbook_gravity_jacobian_sup() / lo
    rho_q4_sq = rho_m + rho_g1 + rho_f * RHO_D1
    eps_q = 3 * rho_m + rho_f + 4 * rho_b * RHO_D1 + 5 + rho_q4_sq
    assert consts.rho_q4**2 == pytest.approx(rho_q4_sq, rel=1e-4)
    assert consts.eps_q == pytest.approx(eps_q, rel=1e-4)  # the grids' sups are within 1e-3 of the true


def test_initial_lyapunov_by_hand(consts: bound.BoundConstants) -> None:
    q0 = np.radians([65.0, -40.0])
    qt0 = np.radians([5.0, -5.0])
    M = TextbookArm(PAPER_TRUE).mass(q0) / consts.rho_Pm
    L = np.diag([PAPER_TRUE["L[1]"], PAPER_TRUE["L[2]"]])
    expected = qt0 @ M @ qt0 + consts.eps_q * qt0 @ qt0 + qt0 @ L @ qt0
    assert bound.initial_lyapunov(PAPER_TRUE, q0, qt0, consts) == pytest.approx(expected, rel=1e-12)
    assert bound.initial_lyapunov(PAPER_TRUE, q0, np.zeros(2), consts) == 0.0


def test_smallest_delta_is_the_smallest() -> None:
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 5.0, 2001)
    beta, eps_q, V0 = 4.0, 40.0, 0.5
    for _ in range(20):
        qt_norm = np.abs(rng.normal(0.05, 0.03, t.size)) * np.exp(-rng.uniform(0, 3) * t)
        delta = bound.smallest_delta(t, qt_norm, beta, eps_q, V0)
        curve = bound.bound_curve(t, beta, eps_q, V0, delta)
        assert np.all(qt_norm**2 <= curve * (1 + 1e-12))
        if delta > 0:
            assert np.any(qt_norm**2 > bound.bound_curve(t, beta, eps_q, V0, 0.999 * delta))


def test_the_controller_starts_where_V0_assumes(make_fmu, consts: bound.BoundConstants) -> None:  # noqa: ANN001
    """V(0) takes s_tilde(0) = 0 and I_tilde_F(0) = q_tilde(0): check both on the controller FMU
    itself at t = 0 (q_dot(0) = q_d_dot(0) = 0, so s(0) = q_tilde(0) by (8))."""
    f = make_fmu("controller")
    q0, qd0 = np.radians([65.0, -40.0]), np.radians([60.0, -45.0])
    f.set({"u_bar[1]": 9.7, "u_bar[2]": 2.3})
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.set({"q[1]": q0[0], "q[2]": q0[1], "q_d[1]": qd0[0], "q_d[2]": qd0[1], "I_P[1]": 4.0, "I_P[2]": 1.0})
    f.slave.exitInitializationMode()
    s_hat = np.array(f.get(["s_hat[1]", "s_hat[2]"]))
    u = np.array(f.get(["u_P[1]", "u_P[2]"])) - [9.7, 2.3]
    beta, g_s, g_I, rho = f.get(["beta", "gamma_s", "gamma_I", "rho_Pm_hat"])
    K_N_hat = np.array(f.get(["K_PN_hat[1]", "K_PN_hat[2]"])) / rho
    R_hat = np.array(f.get(["R_hat[1]", "R_hat[2]"]))
    qt0 = q0 - qd0
    assert np.allclose(s_hat, qt0, rtol=1e-14)            # s_tilde(0) = s(0) - s_hat(0) = 0
    # (30) at t = 0 with I = 0, g_hat(q(0)) = 0: u = -beta gamma_s Gamma_I s_hat(0); then (14), (16)
    Gamma_I = (g_I + R_hat) / K_N_hat
    s_hat_from_u = -u / (beta * g_s * Gamma_I)
    I_Fd0 = -beta * g_s * s_hat_from_u / K_N_hat
    I_tilde_F0 = K_N_hat * (0.0 - I_Fd0) / (beta * g_s)
    assert np.allclose(I_tilde_F0, qt0, rtol=1e-12)
    M = TextbookArm(PAPER_TRUE).mass(q0) / consts.rho_Pm
    L = np.diag([PAPER_TRUE["L[1]"], PAPER_TRUE["L[2]"]])
    expected = s_hat @ M @ s_hat + consts.eps_q * qt0 @ qt0 + I_tilde_F0 @ L @ I_tilde_F0
    assert bound.initial_lyapunov(PAPER_TRUE, q0, qt0, consts) == pytest.approx(expected, rel=1e-12)


def test_joint_dependence_leaves_out_only_the_angles_a_function_does_not_depend_on() -> None:
    """M, B and dM/dq of the two-link arm are invariant under q1, its gravity Jacobian is not; a
    function that changes with q1 by a part in 1e9 keeps its q1 grid (the sup would miss it)."""
    p = model.param_vector(dict(PAPER_TRUE))
    fn = bound.model_functions()
    assert bound.joint_dependence(fn["M"], p) == (False, True)
    assert bound.joint_dependence(fn["Bxy"], p) == (False, True)
    assert bound.joint_dependence(fn["f"], p) == (False, True)
    assert bound.joint_dependence(fn["dg"], p) == (True, True)
    q, pp = ca.SX.sym("q", 2), ca.SX.sym("p", model.N_P)
    weak = ca.Function("weak", [q, pp], [fn["M"](q, pp) * (1.0 + 1e-9 * ca.cos(q[0]))])
    assert bound.joint_dependence(weak, p) == (True, True)
    assert [len(a) for a in bound.joint_axes(fn["M"], p, bound.GRID)] == [1, bound.GRID]
