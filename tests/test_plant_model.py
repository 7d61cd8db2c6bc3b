"""The symbolic plant model (fmu_src/model/rled.py) checked against things it did not produce.

The reference here is the textbook closed form of a two-link planar arm in a vertical plane
(e.g. Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control", sec. 7.3), written out by hand:
q1 from the horizontal, q2 relative to link 1, link centres of mass at lc1, lc2 from their joints,
link inertias I1, I2 about the centres of mass, a point mass m_e at the tip of link 2, the
actuator inertias J on the diagonal of M_P, gravity g downwards (so the gravity terms are
cosines). The structural properties (symmetry, positive definiteness, skew-symmetry of
M_P_dot - 2 B_P, P1 of the paper) are checked numerically, with negative controls showing that
each check does reject a wrong matrix.

test_plant_fmu.py imports TextbookArm and PAPER_TRUE from here for its reference solution.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping

import casadi as ca
import numpy as np
import pytest

from fmu_src.model import rled as model
from textbook import PAPER_NOMINAL, PAPER_TRUE, TextbookArm  # noqa: F401

Params = Mapping[str, float]

# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def fns() -> dict[str, ca.Function]:
    return model.numeric_functions()


def random_params(rng: np.random.Generator) -> dict[str, float]:
    """A physically valid plant unlike the paper's (every term of M_P, B_P, g_P matters)."""
    p = {name: float(v * rng.uniform(0.5, 2.0)) for name, v in PAPER_TRUE.items()}
    p["lc2"] = float(rng.uniform(0.1, 0.9) * p["l2"])
    p["lc1"] = float(rng.uniform(0.1, 0.9) * p["l1"])
    return p


def param_sets() -> list[dict[str, float]]:
    rng = np.random.default_rng(20040601)
    return [PAPER_TRUE, PAPER_NOMINAL] + [random_params(rng) for _ in range(4)]


PARAM_IDS = ["true", "nominal", "random0", "random1", "random2", "random3"]


def pvec(p: Params) -> list[float]:
    return model.param_vector(dict(p))


def mass_of(fns: dict[str, ca.Function], p: Params) -> Callable[[np.ndarray], np.ndarray]:
    pv = pvec(p)
    return lambda q: np.array(fns["rled_mass"](q, pv))


def coriolis_of(fns: dict[str, ca.Function], p: Params) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    pv = pvec(p)
    return lambda q, qd: np.array(fns["rled_coriolis"](q, qd, pv))


def gravity_of(fns: dict[str, ca.Function], p: Params) -> Callable[[np.ndarray], np.ndarray]:
    pv = pvec(p)
    return lambda q: np.array(fns["rled_gravity"](q, pv)).ravel()


def q_grid(n: int = 13) -> list[np.ndarray]:
    axis = np.linspace(-math.pi, math.pi, n)
    return [np.array([a, b]) for a in axis for b in axis]


def mass_dot_fd(mass: Callable[[np.ndarray], np.ndarray], q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """d/dt M_P(q(t)) = sum_i dM/dq_i q_dot_i, as a central difference along q_dot."""
    speed = float(np.linalg.norm(qd))
    if speed == 0.0:
        return np.zeros((2, 2))
    eps = 1e-5 / speed
    return (mass(q + eps * qd) - mass(q - eps * qd)) / (2.0 * eps)


def skew_defect(n: np.ndarray) -> float:
    """|N + N^T| (zero for a skew-symmetric N)."""
    return float(np.abs(n + n.T).max())


def rel_close(a: np.ndarray, b: np.ndarray, rtol: float) -> bool:
    scale = max(float(np.abs(b).max()), 1e-300)
    return float(np.abs(np.asarray(a) - np.asarray(b)).max()) <= rtol * scale


def random_trajectory(fns: dict[str, ca.Function], p: Params, rng: np.random.Generator,
                      n_steps: int = 150, h: float = 2e-3) -> list[np.ndarray]:
    """States along a motion of the model under random voltages and disturbance torques."""
    pv = pvec(p)
    q0 = rng.uniform(-math.pi, math.pi, 2)
    x = np.concatenate([q0, rng.uniform(-3.0, 3.0, 2), rng.uniform(-5.0, 5.0, 2)])
    u = rng.uniform(-60.0, 60.0, 2)
    tau = rng.uniform(-20.0, 20.0, 2)
    out = []
    for _ in range(n_steps):
        x = np.array(fns["rled_rk4"](x, u, tau, pv, h)).ravel()
        out.append(x)
    return out


# ---------------------------------------------------------------- M_P


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_mass_matrix_symmetric_positive_definite(fns: dict[str, ca.Function], p: Params) -> None:
    mass = mass_of(fns, p)
    for q in q_grid():
        m = mass(q)
        assert m.shape == (2, 2)
        assert abs(m[0, 1] - m[1, 0]) <= 1e-14 * abs(m).max(), f"M_P not symmetric at q = {q}: {m}"
        eig = np.linalg.eigvalsh(m)
        assert eig.min() > 0.0, f"M_P not positive definite at q = {q}: eigenvalues {eig}"


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_mass_matrix_equals_textbook(fns: dict[str, ca.Function], p: Params) -> None:
    mass, arm = mass_of(fns, p), TextbookArm(p)
    for q in q_grid():
        assert rel_close(mass(q), arm.mass(q), 1e-13), f"M_P(q = {q}): {mass(q)} != textbook {arm.mass(q)}"


# ---------------------------------------------------------------- g_P


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_gravity_equals_textbook(fns: dict[str, ca.Function], p: Params) -> None:
    grav, arm = gravity_of(fns, p), TextbookArm(p)
    scale = float(np.abs([arm.gravity(q) for q in q_grid()]).max())
    for q in q_grid():
        err = np.abs(grav(q) - arm.gravity(q)).max()
        assert err <= 1e-13 * scale, f"g_P(q = {q}): {grav(q)} != textbook {arm.gravity(q)}"


def test_gravity_convention_q1_from_horizontal(fns: dict[str, ca.Function]) -> None:
    """Arm straight up (q = [pi/2, 0]): no gravity torque; straight out horizontally: the largest."""
    grav = gravity_of(fns, PAPER_TRUE)
    assert np.abs(grav(np.array([math.pi / 2, 0.0]))).max() < 1e-12
    flat = grav(np.array([0.0, 0.0]))
    p = PAPER_TRUE
    moment1 = p["g"] * (p["m1"] * p["lc1"] + p["m2"] * (p["l1"] + p["lc2"]) + p["m_e"] * (p["l1"] + p["l2"]))
    moment2 = p["g"] * (p["m2"] * p["lc2"] + p["m_e"] * p["l2"])
    np.testing.assert_allclose(flat, [moment1, moment2], rtol=1e-13)


# ---------------------------------------------------------------- B_P


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_mdot_minus_2b_skew_along_trajectories(fns: dict[str, ca.Function], p: Params) -> None:
    rng = np.random.default_rng(7)
    mass, cor = mass_of(fns, p), coriolis_of(fns, p)
    checked = 0
    for _ in range(3):
        for x in random_trajectory(fns, p, rng)[::10]:
            q, qd = x[:2], x[2:4]
            m_dot, b = mass_dot_fd(mass, q, qd), cor(q, qd)
            scale = float(np.abs(m_dot).max() + np.abs(b).max())
            assert scale > 0.0
            assert skew_defect(m_dot - 2.0 * b) <= 1e-7 * scale, (
                f"M_P_dot - 2 B_P not skew at q = {q}, q_dot = {qd}: {m_dot - 2.0 * b}")
            # negative control: without B the same check must fail (M_P_dot is symmetric, not 0)
            if abs(qd[1]) > 1e-3:
                assert skew_defect(m_dot) > 1e-3 * scale
            checked += 1
    assert checked >= 30


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_coriolis_equals_textbook(fns: dict[str, ca.Function], p: Params) -> None:
    rng = np.random.default_rng(11)
    cor, arm = coriolis_of(fns, p), TextbookArm(p)
    for _ in range(50):
        q, qd = rng.uniform(-math.pi, math.pi, 2), rng.uniform(-5.0, 5.0, 2)
        assert np.abs(cor(q, qd) - arm.coriolis(q, qd)).max() <= 1e-12 * np.abs(arm.coriolis(q, qd)).max(), (
            f"B_P(q = {q}, q_dot = {qd}) = {cor(q, qd)} != textbook {arm.coriolis(q, qd)}")


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_p1_b_of_x_times_y_equals_b_of_y_times_x(fns: dict[str, ca.Function], p: Params) -> None:
    """P1 of the paper, true for the Christoffel form: B(q, x) y = B(q, y) x."""
    rng = np.random.default_rng(13)
    cor = coriolis_of(fns, p)
    for _ in range(50):
        q, x, y = rng.uniform(-math.pi, math.pi, 2), rng.uniform(-5, 5, 2), rng.uniform(-5, 5, 2)
        lhs, rhs = cor(q, x) @ y, cor(q, y) @ x
        scale = float(np.abs(cor(q, x)).max() * np.abs(y).max() + np.abs(cor(q, y)).max() * np.abs(x).max())
        assert np.abs(lhs - rhs).max() <= 1e-12 * scale, f"B(q,x)y = {lhs} != B(q,y)x = {rhs} at q = {q}"
        # negative control: the transpose (also makes M_dot - 2 B^T skew) violates P1
        lhs_t, rhs_t = cor(q, x).T @ y, cor(q, y).T @ x
        if abs(math.sin(q[1])) > 0.1:
            assert np.abs(lhs_t - rhs_t).max() > 1e-6 * scale


# ---------------------------------------------------------------- holding at rest


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_holding_current_balances_gravity(fns: dict[str, ca.Function], p: Params) -> None:
    """rled_hold: K_PN I_P0 = g_P(q0) and u_hold = R I_P0, against g_P and the textbook."""
    pv, arm = pvec(p), TextbookArm(p)
    grav = gravity_of(fns, p)
    k_pn = np.array([p["K_PN[1]"], p["K_PN[2]"]])
    r = np.array([p["R[1]"], p["R[2]"]])
    for q0 in q_grid(7):
        i0, u_hold = (np.array(v).ravel() for v in fns["rled_hold"](q0, pv))
        scale = float(np.abs(arm.gravity(q0)).max()) + 1e-300
        assert np.abs(k_pn * i0 - grav(q0)).max() <= 1e-13 * scale
        assert np.abs(k_pn * i0 - arm.gravity(q0)).max() <= 1e-13 * scale
        np.testing.assert_allclose(u_hold, r * i0, rtol=1e-15, atol=0.0)


# ---------------------------------------------------------------- the whole right-hand side


@pytest.mark.parametrize("p", param_sets(), ids=PARAM_IDS)
def test_rhs_equals_textbook(fns: dict[str, ca.Function], p: Params) -> None:
    """rled_rhs: M q_ddot + B q_dot + g = K_PN I + tau, L I_dot + R I + K_e q_dot = u."""
    rng = np.random.default_rng(17)
    pv, arm = pvec(p), TextbookArm(p)
    for _ in range(50):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3, 3, 2), rng.uniform(-10, 10, 2)])
        u, tau = rng.uniform(-60, 60, 2), rng.uniform(-20, 20, 2)
        got = np.array(fns["rled_rhs"](x, u, tau, pv)).ravel()
        want = arm.rhs(x, u, tau)
        for part, sl in (("q_dot", slice(0, 2)), ("q_ddot", slice(2, 4)), ("I_dot", slice(4, 6))):
            assert rel_close(got[sl], want[sl], 1e-11), f"{part}: {got[sl]} != textbook {want[sl]} at x = {x}"


def test_rk4_is_one_classical_rk4_step_of_the_textbook_rhs(fns: dict[str, ca.Function]) -> None:
    rng = np.random.default_rng(19)
    pv, arm = pvec(PAPER_TRUE), TextbookArm(PAPER_TRUE)
    for h in (1e-6, 2e-5, 1e-3):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3, 3, 2), rng.uniform(-10, 10, 2)])
        u, tau = rng.uniform(-60, 60, 2), rng.uniform(-20, 20, 2)
        k1 = arm.rhs(x, u, tau)
        k2 = arm.rhs(x + 0.5 * h * k1, u, tau)
        k3 = arm.rhs(x + 0.5 * h * k2, u, tau)
        k4 = arm.rhs(x + h * k3, u, tau)
        want = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        got = np.array(fns["rled_rk4"](x, u, tau, pv, h)).ravel()
        # compare the increments, not the states (the states hide errors in small steps)
        assert rel_close(got - x, want - x, 1e-10), f"h = {h}: {got - x} != {want - x}"


def test_merged_subexpressions_change_no_value() -> None:
    """The generated functions are the model's expressions after common-subexpression
    elimination (rled._function): bitwise the same values as without it, at random points."""
    merged, plain = model.functions(), model.functions(merged=False)
    assert set(merged) == set(plain)
    assert merged["rled_rk4"].n_instructions() < plain["rled_rk4"].n_instructions()
    rng = np.random.default_rng(23)
    for _ in range(200):
        pv = pvec(PAPER_TRUE) * rng.uniform(0.5, 2.0, model.N_P)
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-3, 3, 2), rng.uniform(-10, 10, 2)])
        u, tau, h = rng.uniform(-60, 60, 2), rng.uniform(-20, 20, 2), 10.0 ** rng.uniform(-7, -2)
        d1, d2, s0 = rng.uniform(-1e3, 1e3, 2), rng.uniform(-1e5, 1e5, 2), h * rng.integers(0, 50)
        args = {"rled_rhs": (x, u, tau, pv), "rled_rk4": (x, u, tau, pv, h),
                "rled_rk4_poly": (x, u, d1, d2, tau, pv, s0, h), "rled_hold": (x[:2], pv),
                "rled_mass": (x[:2], pv), "rled_gravity": (x[:2], pv)}
        for name, a in args.items():
            got = [np.array(v) for v in merged[name].call(list(a))]
            want = [np.array(v) for v in plain[name].call(list(a))]
            for g, w in zip(got, want):
                assert np.array_equal(g, w), f"{name}: {g.ravel()} != {w.ravel()}"
