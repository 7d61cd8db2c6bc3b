"""Theorem 2's constants and inequalities (harness/paper/theorem2.py) against independent computations:
closed forms of the textbook arm (tests/textbook.py), dense grids, a second integration method,
and the defining property of each bound (it bounds the quantity along any path)."""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from harness.paper import theorem2 as t2
from harness.system.trajectory import ExponentialTrajectory
from textbook import PAPER_NOMINAL, PAPER_TRUE, TextbookArm

DEG = math.pi / 180
# the controller's nominal model, by the controller FMU's names (typed in: Section IV's nominal values)
NOMINAL_CTRL = {(k.replace("[", "_hat[") if "[" in k else f"{k}_hat"): v for k, v in PAPER_NOMINAL.items()}
PAPER_GAINS = {"gamma_0": 1.3, "gamma_s1": 63.0, "gamma_s2": 15.0, "gamma_s3": 85.0, "gamma_s4": 210.0,
               "gamma_e1": 3.4, "gamma_e2": 0.11, "gamma_e3": 12.0, "gamma_e4": 3.1, "gamma_e5": 150.0,
               "gamma_I1": 1.7, "gamma_I2": 1.3e-3, "gamma_I3": 7.6e-3, "gamma_I4": 2.5e-2, "gamma_I5": 0.39,
               "rho_l": 0.0}
CTRL = {**NOMINAL_CTRL, **PAPER_GAINS}
TRAJ = ExponentialTrajectory(np.radians([60, -45]), np.radians([80, -25]), 2.0)
T = 5.0


@pytest.fixture(scope="module")
def mb() -> t2.ModelBounds:
    return t2.model_bounds(PAPER_TRUE, CTRL)


@pytest.fixture(scope="module")
def consts() -> dict[t2.Reading, t2.Constants]:
    return t2.all_constants(PAPER_TRUE, CTRL, TRAJ, T)


def _grid(n: int) -> np.ndarray:
    return np.linspace(-math.pi, math.pi, n)


@lru_cache(maxsize=4)
def _eigs(which: str) -> tuple[float, float]:
    arm = TextbookArm(PAPER_TRUE if which == "true" else PAPER_NOMINAL)
    e = np.array([np.linalg.eigvalsh(arm.mass(np.array([0.0, q2]))) for q2 in _grid(2001)])
    return float(e[:, 0].min()), float(e[:, 1].max())


def _coupling(p: dict[str, float]) -> float:
    return p["m2"] * p["l1"] * p["lc2"] + p["m_e"] * p["l1"] * p["l2"]


def _dg(p: dict[str, float], q1: float, q2: float) -> np.ndarray:
    """d g_P / dq of the textbook arm, by hand."""
    a1 = (p["m1"] * p["lc1"] + (p["m2"] + p["m_e"]) * p["l1"]) * p["g"]
    a2 = (p["m2"] * p["lc2"] + p["m_e"] * p["l2"]) * p["g"]
    s1, s12 = math.sin(q1), math.sin(q1 + q2)
    return np.array([[-a1 * s1 - a2 * s12, -a2 * s12], [-a2 * s12, -a2 * s12]])


@lru_cache(maxsize=1)
def _dg_sups() -> dict[str, dict[str, float]]:
    lo, lo_hat = _eigs("true")[0], _eigs("nominal")[0]
    c = 1.2 * lo_hat / lo  # K_N K_N_hat^-1 (scalar: both diagonals equal)
    qs = [(q1, q2) for q1 in _grid(181) for q2 in _grid(181)]
    A = np.array([_dg(PAPER_TRUE, *q) for q in qs]) / lo
    Ah = np.array([_dg(PAPER_NOMINAL, *q) for q in qs]) / lo_hat
    mats = {"g1": A, "gg": Ah, "gg1": A - c * Ah}
    return {k: {nm: float(np.linalg.norm(m, o, axis=(1, 2)).max()) for nm, o in (("2", 2), ("F", "fro"))}
            for k, m in mats.items()}


# ------------------------------------------------------------------------------- the model's

def test_rho_kk_is_1_2_rho_Pm_hat_over_rho_Pm(mb: t2.ModelBounds) -> None:
    """A1 for Section IV's diagonal K_N: K_N K_N_hat^-1 = (34.56/28.8) rho_Pm_hat / rho_Pm."""
    assert mb.rho_Pm == pytest.approx(_eigs("true")[0], rel=1e-10)
    assert mb.rho_Pm_hat == pytest.approx(_eigs("nominal")[0], rel=1e-10)
    expected = 1.2 * mb.rho_Pm_hat / mb.rho_Pm
    assert mb.rho_kk_upper == pytest.approx(expected, rel=1e-12)
    assert mb.rho_kk_lower == pytest.approx(expected, rel=1e-12)


def test_rho_kk_bounds_the_quadratic_form_for_unequal_motors() -> None:
    true = {**PAPER_TRUE, "K_PN[2]": 40.0}
    b = t2.model_bounds(true, CTRL)
    ratios = []
    for a in np.linspace(0, math.pi, 721):
        x = np.array([math.cos(a), math.sin(a)])
        K = np.diag([true["K_PN[1]"], true["K_PN[2]"]]) / b.rho_Pm
        Kh = np.diag([28.8, 28.8]) / b.rho_Pm_hat
        ratios.append(x @ K @ np.linalg.inv(Kh) @ x)
    assert b.rho_kk_lower == pytest.approx(min(ratios), rel=1e-9)
    assert b.rho_kk_upper == pytest.approx(max(ratios), rel=1e-9)
    assert b.rho_kk_lower < b.rho_kk_upper


def test_rho_m1_in_closed_form(mb: t2.ModelBounds) -> None:
    """M depends on q2 only: M_dot = q2_dot (-sin q2) h [[2, 1], [1, 0]], whose 2-norm is
    (1 + sqrt 2) h and Frobenius norm sqrt 6 h at |sin q2| = 1."""
    h = _coupling(PAPER_TRUE)
    assert mb.rho_m1["2"] == pytest.approx((1 + math.sqrt(2)) * h / mb.rho_Pm, rel=1e-8)
    assert mb.rho_m1["F"] == pytest.approx(math.sqrt(6) * h / mb.rho_Pm, rel=1e-8)


@pytest.mark.parametrize("name", ["g1", "gg", "gg1"])
@pytest.mark.parametrize("norm", ["2", "F"])
def test_gravity_jacobian_sups_against_a_dense_grid(mb: t2.ModelBounds, name: str, norm: str) -> None:
    """rho_g1 (P5), rho_gg and rho_gg1 (A2): a sup is never below a grid value and comes close."""
    got = getattr(mb, f"rho_{name}")[norm]
    grid = _dg_sups()[name][norm]
    assert got >= grid * (1 - 1e-12)
    assert got == pytest.approx(grid, rel=1e-3)


def test_the_electrical_bounds(mb: t2.ModelBounds) -> None:
    assert mb.rho_l == 6.24e-3
    assert mb.rho_r == pytest.approx({"P5": 2.4, "A1": 0.4}, rel=1e-12)
    assert mb.rho_ke == pytest.approx({"P5": 25.2, "A1": 4.2}, rel=1e-12)
    assert mb.K_N_hat_norm == pytest.approx(28.8 / _eigs("nominal")[0], rel=1e-10)


# ------------------------------------------------------------------------------ the trajectory's

def test_lowpass_against_closed_forms_and_quadrature() -> None:
    t = np.linspace(0.0, 3.0, 3001)
    assert np.allclose(t2.lowpass(t, np.ones_like(t)), -np.expm1(-t), rtol=0, atol=1e-12)
    assert np.allclose(t2.lowpass(t, t), t - 1 + np.exp(-t), rtol=0, atol=1e-12)
    x = np.sin(5 * t) ** 2
    ref = np.exp(-t) * cumulative_trapezoid(np.exp(t) * x, t, initial=0.0)
    assert np.allclose(t2.lowpass(t, x), ref, rtol=0, atol=1e-5)


def test_trajectory_sups_in_closed_form() -> None:
    """q_d_dot = -d a^2 t e^-at peaks at t = 1/a (||d|| a / e); q_d_ddot = -d a^2 (1 - a t) e^-at
    peaks at t = 0 (||d|| a^2)."""
    tr = t2.trajectory_terms(TRAJ, T)
    d = np.linalg.norm(np.radians([20.0, 20.0]))
    assert tr.rho_d1 == pytest.approx(d * 2.0 / math.e, rel=1e-6)
    assert tr.rho_d2 == pytest.approx(d * 4.0, rel=1e-6)
    a, t = 2.0, tr.t
    acc = np.outer(-(1 - a * t) * a * a * np.exp(-a * t), np.radians([-20.0, -20.0]))
    vel = np.outer(-a * a * t * np.exp(-a * t), np.radians([-20.0, -20.0]))
    assert np.allclose(tr.accel_minus, np.linalg.norm(acc - vel, axis=1), rtol=0, atol=1e-6)


def _along(path_q: np.ndarray, t: np.ndarray, reading: t2.Reading, mb: t2.ModelBounds) -> tuple[np.ndarray, np.ndarray]:
    """||h_qd(t)|| of (19) and ||h_Id(t)|| of (22) along a path q(t), from the textbook arm."""
    arm = TextbookArm(PAPER_TRUE)
    qd, qdd = TRAJ.evaluate(t)
    qddd = np.gradient(qdd, t, axis=0, edge_order=2)
    c = 1.2 * mb.rho_Pm_hat / mb.rho_Pm
    w_sd, w_hd, hid_now, hid_f = [], [], [], []
    Ke_t = 25.2 - 21.0 if reading.r == "A1" else 25.2
    R_t = 0.4 if reading.r == "A1" else 2.4
    K_N_hat = 28.8 / mb.rho_Pm_hat
    for k, q in enumerate(path_q):
        M = arm.mass(q) / mb.rho_Pm
        B = arm.coriolis(q, qdd[k]) / mb.rho_Pm
        dg_true = _dg(PAPER_TRUE, *q) / mb.rho_Pm
        dg_hat = _dg(PAPER_NOMINAL, *q) / mb.rho_Pm_hat
        dg_h = dg_true if reading.g_h == "P5" else dg_true - c * dg_hat
        dg_I = dg_true if reading.g_I == "P5" else dg_hat
        # f(a, a)_k = a^T dM/dq_k a: only k = 2, dM/dq2 = -sin q2 h [[2, 1], [1, 0]]
        h = _coupling(PAPER_TRUE) / mb.rho_Pm
        v = qdd[k]
        f = np.array([0.0, -math.sin(q[1]) * h * (2 * v[0] ** 2 + 2 * v[0] * v[1])])
        w_sd.append(M @ (qddd[k] - v) + B @ v)
        w_hd.append(M @ v + 0.5 * f + dg_h @ v)
        hid_now.append(-K_N_hat * Ke_t * v - 6.24e-3 * dg_I @ v)
        hid_f.append(K_N_hat * Ke_t * v + (6.24e-3 - R_t) * dg_I @ v)
    filt = [np.column_stack([t2.lowpass(t, np.array(x)[:, i]) for i in range(2)]) for x in (w_hd, hid_f)]
    return (np.linalg.norm(np.array(w_sd) + filt[0], axis=1), np.linalg.norm(np.array(hid_now) + filt[1], axis=1))


@pytest.mark.parametrize("reading", [t2.DEFAULT, t2.PRINTED])
def test_rho_qd_and_rho_Id_bound_h_qd_and_h_Id_along_any_path(mb: t2.ModelBounds, consts, reading) -> None:  # noqa: ANN001
    """(23): the bounds hold along q(t) = q_d(t) + wild but bounded errors, and the path that
    makes the worst case (q2 where the coupling peaks) comes within a factor of the bound."""
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, T, 801)
    qd, _ = TRAJ.evaluate(t)
    c = consts[reading]
    for _ in range(3):
        wiggle = np.column_stack([np.sin(rng.uniform(1, 20) * t + rng.uniform(0, 6)) for _ in range(2)])
        hq, hI = _along(qd + rng.uniform(0.1, 3.0) * wiggle, t, reading, mb)
        assert np.all(hq <= c.rho_qd * (1 + 1e-9))
        assert np.all(hI <= c.rho_Id * (1 + 1e-9))
        assert hq.max() > 0.2 * c.rho_qd and hI.max() > 0.2 * c.rho_Id


def test_eps_q_under_the_printed_reading_is_the_bound_checks(consts) -> None:  # noqa: ANN001
    from harness.paper import bound
    c = consts[t2.PRINTED]
    b = bound.bound_constants(PAPER_TRUE, c.rho_d1)
    assert c.eps_q == pytest.approx(b.eps_q, rel=1e-12)
    # under the A2 reading only rho_q4 changes, by rho_g1 - rho_gg1
    d = consts[t2.DEFAULT]
    assert d.rho_q4**2 == pytest.approx(c.rho_q4**2 - c.rho_g1 + c.rho_gg1, rel=1e-12)
    assert d.eps_q == pytest.approx(c.eps_q - c.rho_g1 + c.rho_gg1, rel=1e-12)


# ------------------------------------------------------------------------------ the inequalities

def _req(c: t2.Constants) -> dict[str, float]:
    return {g: r for _, g, r in t2.requirements(c)}


def test_gamma_I4_under_both_readings_of_rho_r(consts) -> None:  # noqa: ANN001
    """By hand: 11.6 with rho_r = ||R|| = 2.4, 0.33 with ||R - R_hat|| = 0.4."""
    for rd, rho_r in ((t2.PRINTED, 2.4), (t2.DEFAULT, 0.4)):
        want = 1.5 * (rho_r + 6.24e-3) ** 2 + 1.5 * 6.24e-3**2 + rho_r**2 / 2
        assert _req(consts[rd])["gamma_I4"] == pytest.approx(want, rel=1e-12)
    assert _req(consts[t2.PRINTED])["gamma_I4"] == pytest.approx(11.57, abs=0.01)
    assert _req(consts[t2.DEFAULT])["gamma_I4"] == pytest.approx(0.3276, abs=1e-4)


def test_gamma_I5_printed_and_from_the_appendix(mb: t2.ModelBounds, consts) -> None:  # noqa: ANN001
    c = consts[t2.PRINTED]
    K = 28.8 / _eigs("nominal")[0]
    g1 = _dg_sups()["g1"]["2"]
    w = K * 25.2 + g1 * 6.24e-3                         # (34)
    i1 = (6.24e-3 + 2.4) * g1 + K * 25.2                # (26)
    assert c.rho_wI1 == pytest.approx(w, rel=1e-3) and c.rho_I1 == pytest.approx(i1, rel=1e-3)
    assert _req(c)["gamma_I5"] == pytest.approx(3 * w + i1**2 + 2 * i1**2 / c.rho_qd, rel=2e-3)
    d = consts[t2.DEFAULT]
    want = 3 * d.rho_wI1**2 + d.rho_I1**2 + 2 * d.rho_Id**2 / d.rho_qd   # (44), (71)
    assert _req(d)["gamma_I5"] == pytest.approx(want, rel=1e-12)


def test_gamma_0_of_38_by_hand(consts) -> None:  # noqa: ANN001
    c = consts[t2.DEFAULT]
    qt0 = np.radians([5.0, -5.0])
    want = 2 / c.rho_qd * (c.rho_m + c.eps_q + 6.24e-3) * float(qt0 @ qt0)  # q_d_dot(0) = 0, g_hat(q(0)) = 0
    assert t2.gamma0_required(c, qt0, np.zeros(2)) == pytest.approx(want, rel=1e-12)
    assert t2.gamma0_required(c, np.zeros(2), np.zeros(2)) == 0.0


def test_rows_name_only_the_axes_that_matter(consts) -> None:  # noqa: ANN001
    rows = t2.hypothesis_rows(consts, CTRL, [("caption", np.radians([5.0, -5.0]), np.zeros(2))])
    gains = {r["gain"] for r in rows}
    assert gains == set(t2.GAINS)
    by = {g: [r for r in rows if r["gain"] == g] for g in gains}
    assert [r["reading"] for r in by["gamma_e1"]] == ["every reading"]
    assert sorted(r["reading"] for r in by["gamma_I4"]) == ["r=A1", "r=P5"]
    for g, rs in by.items():
        assert sum(r["default"] for r in rs) == 1, g   # exactly one row is the default reading
        assert len({r["required"] for r in rs}) == len(rs)


def test_the_papers_gains_fail_gamma_I4_gamma_I5_and_rho_l(consts) -> None:  # noqa: ANN001
    rows = t2.hypothesis_rows(consts, CTRL, [("caption", np.radians([5.0, -5.0]), np.zeros(2))])
    failing = {r["gain"] for r in rows if not r["holds"]}
    assert failing == {"gamma_I4", "gamma_I5", "rho_l"}
    assert all(not r["holds"] for r in rows if r["gain"] in ("gamma_I5", "rho_l"))   # under every reading
    assert t2.verdict(rows) == (False, False)
    cell = {s["gain"]: s["failing readings"] for s in t2.summary_rows(rows)}   # the report's cells: short
    assert cell["gamma_I5"] == cell["rho_l"] == cell["gamma_I4"] == "every reading" and cell["gamma_s1"] == "none"
    assert t2.readings_text(["a", "b", "c"], ["a", "b"]) == "2 of 3: all but c"
    assert t2.readings_text(["a", "b", "c"], ["a"]) == "a"


def test_the_list_shifted_by_one_satisfies_the_default_reading(consts) -> None:  # noqa: ANN001
    """Section IV's gamma_I4 = 0.025, gamma_I5 = 0.39, gamma_I6 = 2.1e4 read as the beta
    coefficient, gamma_I4 and gamma_I5: then (37) holds under the default reading, not under all."""
    shifted = {**CTRL, "gamma_I4": 0.39, "gamma_I5": 2.1e4, "rho_l": 6.24e-3}
    rows = t2.hypothesis_rows(consts, shifted, [("caption", np.radians([5.0, -5.0]), np.zeros(2))])
    ok_default, ok_all = t2.verdict(rows)
    assert ok_default and not ok_all
    assert 0.025 >= 6.24e-3 / 4   # the beta coefficient (1/4) rho_l of (29)
