"""The plant FMU (dist/rled_plant.fmu): what is particular to the plant.

Acceptance items of the plant issue: rest under the holding voltage, open-loop accuracy against an
independent stiff solution of the textbook model, the RK4 sub-step bound, refusal of bad parameters
and of diverging or unbounded steps with a log message naming what is wrong. The FMI behaviour it
shares with the controller (validation by two tools, call sequence, FMU state in and out of process,
two instances, exports and dependencies of the library, ...) is in test_fmi_conformance.py.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pytest
from fmpy import read_model_description
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fmi_raw import FmuLike, assert_logged  # noqa: E402
from textbook import PAPER_TRUE, TextbookArm  # noqa: E402

STATE = ["q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]"]
OUTPUTS = STATE + ["u_hold[1]", "u_hold[2]"]
Q0_PAPER = np.radians([65.0, -40.0])   # Section IV, q(0)
STEP_V = np.array([5.0, -3.0])         # voltage step on top of u_hold: ~14 deg on joint 1 in 1 s
HORIZON = 1.0
CHECKPOINTS = np.linspace(0.0, HORIZON, 21)
RTOL_TRAJ = 1e-6
H_MAX_DEFAULT = 1e-3                  # docs/plant.md, "Integration"


@pytest.fixture(scope="module")
def plant_md(plant_path: Path):  # noqa: ANN201 (fmpy ModelDescription)
    return read_model_description(str(plant_path))


# ---------------------------------------------------------------- stepping helpers


def initialize(f: FmuLike, params: dict[str, float] | None = None,
               dv: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """Set parameters, read u_hold in initialisation mode, apply u_P = u_hold + dv; returns u_hold."""
    f.slave.setupExperiment(startTime=0.0)
    if params:
        f.set(params)
    f.slave.enterInitializationMode()
    u_hold = np.array(f.get(["u_hold[1]", "u_hold[2]"]))
    f.set({"u_P[1]": u_hold[0] + dv[0], "u_P[2]": u_hold[1] + dv[1]})
    f.slave.exitInitializationMode()
    return u_hold


def state_of(f: FmuLike) -> np.ndarray:
    return np.array(f.get(STATE))


def run_segments(f: FmuLike, segments: Sequence[Sequence[float]], t: float = 0.0) -> np.ndarray:
    """Step through each segment's step sizes; the state at the start and after each segment."""
    out = [state_of(f)]
    for seg in segments:
        for h in seg:
            f.slave.doStep(t, h)
            t += h
        out.append(state_of(f))
    return np.array(out)


def advance(f: FmuLike, steps: Sequence[float], t: float = 0.0) -> float:
    """Step through `steps` from t; returns the new communication point (summed like a master)."""
    for h in steps:
        f.slave.doStep(t, h)
        t += h
    return t


def fixed_segments(h: float, checkpoints: np.ndarray) -> list[list[float]]:
    return [[h] * round((b - a) / h) for a, b in zip(checkpoints[:-1], checkpoints[1:])]


# From below a microsecond to milliseconds, in an irregular order; clipped to hit the checkpoints.
VARIABLE_CYCLE = [1e-3, 3.3e-6, 2.7e-4, 1e-6, 7.9e-4, 4.1e-5, 1.3e-7, 5e-4, 1.7e-5, 2e-3, 6.1e-5]


def variable_segments(checkpoints: np.ndarray) -> list[list[float]]:
    segs, k, t = [], 0, float(checkpoints[0])
    for tc in checkpoints[1:]:
        seg = []
        while tc - t > 1e-13:
            h = min(VARIABLE_CYCLE[k % len(VARIABLE_CYCLE)], tc - t)
            seg.append(h)
            t += h
            k += 1
        segs.append(seg)
    return segs


# ---------------------------------------------------------------- the independent reference


def textbook_reference(checkpoints: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Radau (rtol 1e-10) on the textbook model from rest at q0 under u_hold + dv, restarted at each
    checkpoint so that every compared value is a step end point, not dense output."""
    arm = TextbookArm(PAPER_TRUE)
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]]) * i0 + dv
    tau = np.zeros(2)
    x = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    out = [x]
    for a, b in zip(checkpoints[:-1], checkpoints[1:]):
        sol = solve_ivp(lambda _t, y: arm.rhs(y, u, tau), (a, b), x, method="Radau",
                        rtol=1e-10, atol=1e-14)
        assert sol.success, sol.message
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return textbook_reference(CHECKPOINTS, STEP_V)


# ================================================================ (1) at rest under u_hold


@pytest.mark.parametrize("q0", [Q0_PAPER, np.array([-0.4, 1.9]), np.array([2.5, -2.2])],
                         ids=["paper", "other", "far"])
def test_held_at_rest_by_u_hold(make_fmu: Callable[..., FmuLike], q0: np.ndarray) -> None:
    f = make_fmu("plant")
    u_hold = initialize(f, {"q0[1]": q0[0], "q0[2]": q0[1]})
    arm = TextbookArm(PAPER_TRUE)
    r = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]])
    np.testing.assert_allclose(u_hold, r * arm.holding_current(q0), rtol=1e-12)
    end = run_segments(f, [[1e-3] * 1000])[-1]
    assert np.abs(end[:2] - q0).max() < 1e-9, f"q(1 s) - q0 = {end[:2] - q0}"
    assert np.abs(end[2:4]).max() < 1e-8
    np.testing.assert_allclose(end[4:], arm.holding_current(q0), rtol=1e-12)


# ================================================================ (2) open-loop accuracy


def assert_matches_reference(got: np.ndarray, ref: np.ndarray, what: str) -> None:
    """Each state component within RTOL_TRAJ of its range of motion (stricter than relative to
    the value itself: q1 moves 0.24 rad about 1.1 rad)."""
    motion = np.abs(ref - ref[0]).max(axis=0)
    assert (motion > 0).all()
    err = np.abs(got - ref).max(axis=0)
    bad = {STATE[i]: float(err[i] / motion[i]) for i in range(6) if err[i] > RTOL_TRAJ * motion[i]}
    assert not bad, f"{what}: relative error above {RTOL_TRAJ}: {bad}"


# The 1e-6 s case runs the full 1 s too (1e6 fmpy calls take about 1.5 s here; the brief allowed a
# shorter horizon if that were too slow, it is not).
@pytest.mark.parametrize("h", [1e-6, 1e-5, 1e-4, 1e-3, "variable"])
def test_open_loop_matches_independent_stiff_solution(make_fmu: Callable[..., FmuLike],
                                                     reference: np.ndarray, h: float | str) -> None:
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    segments = variable_segments(CHECKPOINTS) if h == "variable" else fixed_segments(float(h), CHECKPOINTS)
    if h == "variable":
        sizes = [s for seg in segments for s in seg]
        assert min(sizes) < 1e-6 and max(sizes) >= 1e-3 and len(set(sizes)) > 10
    got = run_segments(f, segments)
    assert_matches_reference(got, reference, f"communication step {h}")
    # and the arm did move noticeably (the comparison is not between two resting states)
    assert abs(reference[-1][0] - reference[0][0]) > 0.1


def test_reference_is_sensitive_to_a_small_model_change(reference: np.ndarray) -> None:
    """Negative control: the accuracy check rejects a tip mass off by 1e-4 relative."""
    heavier = dict(PAPER_TRUE, m_e=PAPER_TRUE["m_e"] * (1 + 1e-4))
    arm = TextbookArm(heavier)
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([heavier["R[1]"], heavier["R[2]"]]) * i0 + STEP_V
    x0 = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    sol = solve_ivp(lambda _t, y: arm.rhs(y, u, np.zeros(2)), (0.0, HORIZON), x0, method="Radau",
                    rtol=1e-8, atol=1e-12, t_eval=CHECKPOINTS)
    with pytest.raises(AssertionError):
        assert_matches_reference(sol.y.T, reference, "heavier plant")


# h_max * R / L = 3.85 (h_max at its maximum), 3.0 (a small but legal inductance), and motors whose
# electromechanical mode (sqrt(K_e K_PN / (L rho_Pm)), about 4e3 /s) is ten times faster than R/L:
# with the armature's L/R alone bounding the sub-step, RK4 returned OK off by 1.4e-6 of the state's scale
# after the first step (measured)
@pytest.mark.parametrize("params,h", [({"h_max": 1e-2}, 1e-2), ({"L[1]": 1.6e-5}, 2e-5),
                                      ({"h_max": 1e-2, "J[1]": 0.0, "J[2]": 0.0, "K_e[1]": 500.0,
                                        "K_PN[1]": 500.0, "K_e[2]": 500.0, "K_PN[2]": 500.0}, 1e-3)],
                         ids=["largest_h_max", "small_L", "fast_motors"])
def test_legal_parameters_never_give_unstable_integration(make_fmu: Callable[..., FmuLike],
                                                          params: dict[str, float], h: float) -> None:
    """Every value the model description allows must give either an accurate result or an
    error, never fmi2OK with garbage: explicit RK4 is unstable for h_max * R / L > 2.78."""
    p = dict(PAPER_TRUE, **{k: v for k, v in params.items() if k in PAPER_TRUE})
    arm = TextbookArm(p)
    f = make_fmu("plant")
    try:
        initialize(f, params, dv=STEP_V)
    except Exception:
        assert_logged(f, next(iter(params)))
        return
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([p["R[1]"], p["R[2]"]]) * i0 + STEP_V
    x = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    t = 0.0
    for _ in range(20):
        try:
            f.slave.doStep(t, h)
        except Exception:
            assert f.messages(min_status=3)
            return
        sol = solve_ivp(lambda _t, y: arm.rhs(y, u, np.zeros(2)), (t, t + h), x, method="Radau",
                        rtol=1e-10, atol=1e-14)
        x, t = sol.y[:, -1], t + h
        got = state_of(f)
        scale = np.maximum(np.abs(x), 1.0)
        assert (np.abs(got - x) <= 1e-6 * scale).all(), (
            f"{params}: fmi2DoStep returned OK at t = {t} with a state off by {np.abs(got - x) / scale}")


@pytest.mark.parametrize("params", [{}, {"h_max": 1e-2}, {"h_max": 1e-2, "J[1]": 0.0, "J[2]": 0.0, "K_e[1]": 500.0,
                                                          "K_PN[1]": 500.0, "K_e[2]": 500.0, "K_PN[2]": 500.0},
                                    {"L[1]": 0.5, "L[2]": 0.5}],
                         ids=["paper", "paper_largest_h_max", "fast_motors", "slow_motors_default_h_max"])
def test_the_substep_bound_by_hand(make_fmu: Callable[..., FmuLike], params: dict[str, float]) -> None:
    """h_substep = min(h_max, 0.1 / max_i(R/L, sqrt(K_e K_PN / (L rho_Pm)))), rho_Pm of the
    textbook arm's inertia matrix on a dense q2 grid. h_max's default is docs/plant.md's 1e-3 s:
    only slow motors (L = 0.5 H: 0.1 / r = 8.5e-3 s) let it bind."""
    p = dict(PAPER_TRUE, **{k: v for k, v in params.items() if k in PAPER_TRUE})
    arm = TextbookArm(p)
    rho = min(np.linalg.eigvalsh(arm.mass(np.array([0.0, q2])))[0] for q2 in np.linspace(0, 2 * np.pi, 3601))
    rate = max(max(p[f"R[{i}]"] / p[f"L[{i}]"], np.sqrt(p[f"K_e[{i}]"] * p[f"K_PN[{i}]"] / (p[f"L[{i}]"] * rho)))
               for i in (1, 2))
    want = min(params.get("h_max", H_MAX_DEFAULT), 0.1 / rate)
    f = make_fmu("plant")
    initialize(f, params)
    assert f.get(["h_substep"])[0] == pytest.approx(want, rel=1e-4)


# ================================================================ (4) bad input


@pytest.mark.parametrize("name,value", [
    ("m1", 0.0), ("m1", -1.0), ("m2", 0.0), ("m_e", -0.5), ("L[1]", 0.0), ("L[2]", -1e-3),
    ("l1", 0.0), ("l2", -1.0), ("R[1]", 0.0), ("K_PN[2]", 0.0),
    ("l1", math.nan), ("J[2]", math.nan), ("q0[1]", math.nan), ("K_e[1]", math.inf), ("h_max", 0.0),
])
def test_invalid_parameter_refused_with_its_name(make_fmu: Callable[..., FmuLike], plant_md, name: str,  # noqa: ANN001
                                                 value: float) -> None:
    f = make_fmu("plant")
    with pytest.raises(Exception):
        f.set({name: value})
    assert_logged(f, name)
    # nothing was changed: the FMU still initialises with the start value
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    start = {v.name: float(v.start) for v in plant_md.modelVariables if v.start is not None}
    assert f.get([name]) == [start[name]]
    f.slave.exitInitializationMode()
    f.slave.doStep(0.0, 1e-3)


@pytest.mark.parametrize("volts,h,words", [
    (1e30, 1e-5, ("diverges", "I_P")),     # huge but finite after the step: the runaway check
    (1e30, 1e-2, ("non-finite",)),         # overflows to inf/NaN within the step
    (-1e300, 1e-4, ("non-finite",)),
])
def test_diverging_state_refused_not_garbage(make_fmu: Callable[..., FmuLike], volts: float, h: float,
                                            words: tuple[str, ...]) -> None:
    f = make_fmu("plant")
    initialize(f)
    f.slave.doStep(0.0, 1e-3)
    last_good = f.get(OUTPUTS)
    f.set({"u_P[1]": volts})
    with pytest.raises(Exception):
        f.slave.doStep(1e-3, h)
    assert_logged(f, "fmi2DoStep", *words)
    after = f.get(OUTPUTS)
    assert np.isfinite(after).all()
    assert after == last_good, "a refused step must leave the last good state"
    with pytest.raises(Exception):
        f.slave.doStep(1e-3 + h, 1e-3)  # error state: no further steps
    f.slave.reset()  # but it can be reset and used again
    initialize(f)
    f.slave.doStep(0.0, 1e-3)


def test_outputs_after_a_failed_step_are_the_last_good_state(make_fmu: Callable[..., FmuLike]) -> None:
    """After fmi2Error the master may still read outputs for diagnosis: they must be the state at
    the last successful communication point, even when it did not read them before."""
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    t = advance(f, [1e-3] * 100)
    ref = make_fmu("plant")
    initialize(ref, dv=STEP_V)
    run_segments(ref, [[1e-3] * 100])
    f.set({"u_P[1]": 1e30})
    with pytest.raises(Exception):
        f.slave.doStep(t, 1e-5)
    assert f.get(STATE) == ref.get(STATE)


@pytest.mark.parametrize("h_max,h", [(1e-9, 1.00001e-2), (2e-5, 201.0)])
def test_step_needing_too_many_substeps_refused(make_fmu: Callable[..., FmuLike], h_max: float, h: float) -> None:
    f = make_fmu("plant")
    initialize(f, {"h_max": h_max})
    t0 = time.perf_counter()
    with pytest.raises(Exception):
        f.slave.doStep(0.0, h)
    assert time.perf_counter() - t0 < 0.5, "refused only after doing the work"
    assert_logged(f, "sub-steps", "h_max")


def test_tiny_h_max_works_for_short_steps(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    initialize(f, {"h_max": 1e-9}, dv=STEP_V)
    f.slave.doStep(0.0, 1e-5)  # 1e4 sub-steps
    g = make_fmu("plant")
    initialize(g, dv=STEP_V)
    g.slave.doStep(0.0, 1e-5)
    # 1e4 sub-steps against one: equal up to rounding
    np.testing.assert_allclose(state_of(f), state_of(g), rtol=1e-9, atol=1e-15)
    assert state_of(f)[4] != state_of(f)[5]


def test_outputs_readable_in_initialization_mode(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    arm = TextbookArm(PAPER_TRUE)
    r = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]])

    def expect(q0: np.ndarray) -> list[float]:
        i0 = arm.holding_current(q0)
        return [*q0, 0.0, 0.0, *i0, *(r * i0)]

    np.testing.assert_allclose(f.get(OUTPUTS), expect(Q0_PAPER), rtol=1e-12, atol=0.0)
    # outputs follow a parameter changed in initialisation mode (initial unknowns depend on it)
    q0 = np.array([0.2, 1.3])
    f.set({"q0[1]": q0[0], "q0[2]": q0[1]})
    np.testing.assert_allclose(f.get(OUTPUTS), expect(q0), rtol=1e-12, atol=0.0)
    f.slave.exitInitializationMode()
    np.testing.assert_allclose(f.get(OUTPUTS), expect(q0), rtol=1e-12, atol=0.0)
