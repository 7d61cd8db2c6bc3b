"""The plant FMU's polynomial input (fmi2SetRealInputDerivatives on u_P, orders 1-2; FMI 3.0: the
derivative inputs der_1_u_P[i], der_2_u_P[i]).

Zero derivatives are the held-input step bit for bit (the generated rled_rk4, as without them); the
polynomial path is bitwise a Python loop of the same generated function (rled_rk4_poly through
CasADi) with the sub-steps the FMU takes; a ramp is integrated as accurately as a held input
(against a stiff solution of the textbook model with the same ramp); the derivatives hold for one
step, travel with the FMU state, and are refused on other inputs and orders.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fmi_raw import assert_logged  # noqa: E402
from textbook import PAPER_TRUE, TextbookArm  # noqa: E402

from fmu_src.model import rled  # noqa: E402
from harness.system.fmu import Fmu, FMICallException, load  # noqa: E402

STATE = ["q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]"]
U = ["u_P[1]", "u_P[2]"]
DV = np.array([5.0, -3.0])   # on top of u_hold
# steps of one sub-step, of a few, of many (h_substep is 2.6e-4 s for the paper's arm)
STEPS = (1e-6, 3.7e-5, 2.6e-4, 1.1e-3, 7.3e-3)
ROOT = Path(__file__).resolve().parents[1]


def start(f: Fmu) -> np.ndarray:
    """Initialised at the paper's q0 under u_hold + DV; returns that u_P."""
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    u = np.array(f.get(["u_hold[1]", "u_hold[2]"])) + DV
    f.set(dict(zip(U, u)))
    f.exit_initialization_mode()
    return u


@pytest.fixture
def fmi2_and_fmi3(make_fmu: Callable[..., Fmu], plant3_path: Path) -> Iterator[tuple[Fmu, Fmu]]:
    """The FMI 2.0 and the FMI 3.0 plant, both started by start()."""
    f = make_fmu("plant")
    g = load(plant3_path, "plant3")
    try:
        start(f)
        start(g)
        yield f, g
    finally:
        g.free()


def set_derivatives(f: Fmu, d1: np.ndarray, d2: np.ndarray) -> None:
    f.set_input_derivatives([*U, *U], [1, 1, 2, 2], [*d1, *d2])


def state(f: Fmu) -> np.ndarray:
    return np.array(f.get(STATE))


def python_step(f: Fmu, x: np.ndarray, u: np.ndarray, d1: np.ndarray | None, d2: np.ndarray | None,
                h: float) -> np.ndarray:
    """The plant's do_step in Python: the same sub-steps (n = ceil(h / h_substep), dt = h / n, the
    sub-step k starting at k dt) through CasADi's own evaluation of the generated functions."""
    fns = rled.numeric_functions()
    p = rled.param_vector(dict(zip(rled.PARAM_NAMES, f.get(list(rled.PARAM_NAMES)))))
    h_sub = f.get(["h_substep"])[0]
    n = max(1, int(math.ceil(h / h_sub)))
    dt = h / float(n)
    tau = [0.0, 0.0]
    for k in range(n):
        if d1 is None:
            x = np.array(fns["rled_rk4"](x, u, tau, p, dt)).ravel()
        else:
            x = np.array(fns["rled_rk4_poly"](x, u, d1, d2, tau, p, float(k) * dt, dt)).ravel()
    return x


def test_zero_derivatives_are_the_held_step_bitwise(make_fmu: Callable[..., Fmu]) -> None:
    """Derivatives set to zero before every step: the same states, bit for bit, as no derivatives,
    and both the Python loop of rled_rk4 (the held-input code)."""
    f, g = make_fmu("plant"), make_fmu("plant")
    u = start(f)
    start(g)
    x = state(f)
    t = 0.0
    for h in STEPS * 3:
        set_derivatives(f, np.zeros(2), np.zeros(2))
        f.do_step(t, h)
        g.do_step(t, h)
        x = python_step(f, x, u, None, None, h)
        t += h
        assert state(f).tobytes() == state(g).tobytes()
        assert state(f).tobytes() == x.tobytes()


@pytest.mark.parametrize("orders", [1, 2])
def test_the_polynomial_step_is_the_python_loop_bitwise(make_fmu: Callable[..., Fmu], orders: int) -> None:
    rng = np.random.default_rng(7 + orders)
    f = make_fmu("plant")
    u = start(f)
    x = state(f)
    t = 0.0
    for h in STEPS * 2:
        d1 = rng.uniform(-2e3, 2e3, 2)
        d2 = rng.uniform(-1e6, 1e6, 2) if orders == 2 else np.zeros(2)
        set_derivatives(f, d1, d2)
        f.do_step(t, h)
        x = python_step(f, x, u, d1, d2, h)
        t += h
        assert state(f).tobytes() == x.tobytes(), f"h = {h}"


def test_the_fmi3_derivative_inputs_step_as_fmi2_derivatives_bitwise(fmi2_and_fmi3: tuple[Fmu, Fmu]) -> None:
    f, g = fmi2_and_fmi3
    rng = np.random.default_rng(3)
    t = 0.0
    for k, h in enumerate(STEPS * 2):
        d1, d2 = rng.uniform(-2e3, 2e3, 2), rng.uniform(-1e6, 1e6, 2)
        if k % 3 == 2:   # held steps in between: FMI 3.0's inputs set to zero again
            d1, d2 = np.zeros(2), np.zeros(2)
        set_derivatives(f, d1, d2)
        set_derivatives(g, d1, d2)
        f.do_step(t, h)
        g.do_step(t, h)
        t += h
        assert state(f).tobytes() == state(g).tobytes()


def test_a_ramp_is_integrated_as_accurately_as_a_held_input(make_fmu: Callable[..., Fmu]) -> None:
    """u_P from u0 to u1 over H = 10 ms as a ramp: the FMU's state against Radau (rtol 1e-10) on the
    textbook model with the same ramp; the ramp does change the step (against holding u0)."""
    arm = TextbookArm(PAPER_TRUE)
    H, slope = 1e-2, np.array([800.0, -500.0])
    f, g = make_fmu("plant"), make_fmu("plant")
    u0 = start(f)
    start(g)
    x0 = state(f)
    set_derivatives(f, slope, np.zeros(2))
    f.do_step(0.0, H)
    g.do_step(0.0, H)
    sol = solve_ivp(lambda t, y: arm.rhs(y, u0 + slope * t, np.zeros(2)), (0.0, H), x0, method="Radau",
                    rtol=1e-10, atol=1e-14)
    assert sol.success
    want, got, held = sol.y[:, -1] - x0, state(f) - x0, state(g) - x0
    scale = np.abs(want).max()
    assert np.abs(got - want).max() <= 1e-7 * scale
    assert np.abs(held - want).max() > 1e-3 * scale     # the test sees the ramp


def test_derivatives_hold_for_one_step_and_travel_with_the_fmu_state(make_fmu: Callable[..., Fmu]) -> None:
    f, g = make_fmu("plant"), make_fmu("plant")
    start(f)
    start(g)
    set_derivatives(f, np.array([900.0, -300.0]), np.array([2e5, 1e5]))
    s = f.get_fmu_state()
    f.do_step(0.0, 1e-3)
    after_ramp = state(f)
    f.do_step(1e-3, 1e-3)      # held again
    g.set_fmu_state(s)         # g is another instance: the state carries the derivatives
    g.do_step(0.0, 1e-3)
    assert state(g).tobytes() == after_ramp.tobytes()
    g.do_step(1e-3, 1e-3)
    assert state(g).tobytes() == state(f).tobytes()
    f.free_fmu_state(s)


@pytest.mark.parametrize("name, order", [("tau_dist[1]", 1), ("u_P[1]", 3), ("u_P[2]", 0)])
def test_other_inputs_and_orders_are_refused(make_fmu: Callable[..., Fmu], name: str, order: int) -> None:
    f = make_fmu("plant")
    start(f)
    with pytest.raises(FMICallException):
        f.set_input_derivatives([name], [order], [1.0])
    assert_logged(f, name)


def test_derivatives_are_refused_under_a_voltage_limit(make_fmu: Callable[..., Fmu]) -> None:
    """With u_max > 0 the armature sees the clamped voltage, which a polynomial over the step would
    cross unseen: a non-zero derivative is refused with a logged reason, a zero one (held) is not."""
    f = make_fmu("plant")
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    f.set({"u_max": 48.0})
    f.exit_initialization_mode()
    f.set_input_derivatives(["u_P[1]"], [1], [0.0])
    with pytest.raises(FMICallException):
        f.set_input_derivatives(["u_P[1]"], [1], [10.0])
    assert_logged(f, "voltage limit")


def test_a_refused_step_leaves_no_derivative_behind_in_fmi3(fmi2_and_fmi3: tuple[Fmu, Fmu]) -> None:
    """FMI 3.0: derivative inputs set, the step refused (too many sub-steps), the inputs set back to
    zero: the next step is held, bitwise the FMI 2.0 FMU's held step (the core passes the zeros on
    although it skips derivative inputs that stay zero)."""
    f, g = fmi2_and_fmi3
    set_derivatives(g, np.array([900.0, -300.0]), np.array([2e5, 1e5]))
    with pytest.raises(FMICallException):
        g.do_step(0.0, 5e3)    # more than 10^7 sub-steps: refused before any work
    set_derivatives(g, np.zeros(2), np.zeros(2))
    g.do_step(0.0, 1e-3)
    f.do_step(0.0, 1e-3)
    assert state(f).tobytes() == state(g).tobytes()


def test_fmi3_derivative_inputs_restored_with_a_state_are_passed_on(fmi2_and_fmi3: tuple[Fmu, Fmu]) -> None:
    """FMI 3.0: a state saved with non-zero derivative inputs, the inputs set to zero and a held
    step taken, the state restored: its step is the ramp again (the core looks at the restored
    inputs), bitwise the FMI 2.0 FMU's ramp step from the same start."""
    f, g = fmi2_and_fmi3
    d1, d2 = np.array([900.0, -300.0]), np.array([2e5, 1e5])
    set_derivatives(g, d1, d2)
    s = g.get_fmu_state()
    set_derivatives(g, np.zeros(2), np.zeros(2))
    g.do_step(0.0, 1e-3)
    held = state(g)
    g.set_fmu_state(s)
    g.do_step(0.0, 1e-3)
    set_derivatives(f, d1, d2)
    f.do_step(0.0, 1e-3)
    assert state(f).tobytes() == state(g).tobytes()
    assert state(g).tobytes() != held.tobytes()
    g.free_fmu_state(s)
