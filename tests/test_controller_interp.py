"""Interpolated inputs of the controller FMU (canInterpolateInputs): a cubic q(t) passed through
fmi2SetRealInputDerivatives gives the exact response of the continuous-time observer (15).

The reference is independent of the C's phi-functions: the matrix exponential (scipy) of the
augmented linear system [s_e, Z, q_tilde, q_tilde', q_tilde'', q_tilde'''] in the observer's
original coordinates, whose q_tilde part is a chain of integrators (exactly cubic).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from harness.paper.oya_reference import OyaReference

Q_D = [math.radians(60.0), math.radians(-45.0)]
# q(t) - q_d = cubic per joint: coefficients of 1, t, t^2, t^3 (rad, rad/s, ...)
CUBIC = np.array([[math.radians(5.0), -0.8, 3.0, -40.0], [math.radians(-5.0), 0.5, -2.0, 25.0]])


def cubic(t: float) -> np.ndarray:
    """q_tilde and its derivatives of orders 1..3 at t, per joint: shape (2, 4)."""
    a = CUBIC
    return np.column_stack([a[:, 0] + a[:, 1] * t + a[:, 2] * t**2 + a[:, 3] * t**3,
                            a[:, 1] + 2 * a[:, 2] * t + 3 * a[:, 3] * t**2,
                            2 * a[:, 2] + 6 * a[:, 3] * t, 6 * a[:, 3]])


def exact(ref: OyaReference, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(s_hat(t), Z(t)) of (15) for the cubic q_tilde, from s_e(0) = -c q_tilde(0), Z(0) = 0."""
    ge, c = ref.gamma_e, ref.c
    A = np.zeros((6, 6))
    A[0, 0], A[0, 2] = -ge, -ge * c      # s_e' = gamma_e q_tilde - gamma_e s_hat
    A[1, 0], A[1, 2] = 1.0, c + 1.0      # Z' = s_hat = (c + 1) q_tilde + s_e
    A[2, 3] = A[3, 4] = A[4, 5] = 1.0    # q_tilde''' constant
    s_hat, Z = np.empty(2), np.empty(2)
    E = scipy.linalg.expm(A * t)
    for i in range(2):
        d0 = cubic(0.0)[i]
        z0 = np.array([-c * d0[0], 0.0, d0[0], d0[1], d0[2], d0[3]])
        z = E @ z0
        s_hat[i] = (c + 1.0) * z[2] + z[0]
        Z[i] = z[1]
    return s_hat, Z


def drive(f, beta: float, h: float, n: int, with_derivatives: bool) -> tuple[list, OyaReference]:  # noqa: ANN001
    f.set({"beta": beta})
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    q0 = cubic(0.0)[:, 0] + Q_D
    f.set({"q[1]": q0[0], "q[2]": q0[1], "q_d[1]": Q_D[0], "q_d[2]": Q_D[1]})
    f.slave.exitInitializationMode()
    ref = OyaReference(f.start_values() | {"beta": beta})
    vrs = [f.vr["q[1]"]] * 3 + [f.vr["q[2]"]] * 3
    out = []
    for k in range(n):
        t = k * h
        d = cubic(t)
        f.set({"q[1]": d[0, 0] + Q_D[0], "q[2]": d[1, 0] + Q_D[1]})
        out.append((t, np.array(f.get(["s_hat[1]", "s_hat[2]", "int_s_hat[1]", "int_s_hat[2]"]))))
        if with_derivatives:
            f.slave.setRealInputDerivatives(vrs, [1, 2, 3, 1, 2, 3], [*d[0, 1:], *d[1, 1:]])
        f.slave.doStep(t, h)
    return out, ref


@pytest.mark.parametrize("beta", [2.0, 10.0])
@pytest.mark.parametrize("h", [1e-6, 1e-4, 1e-3])
def test_cubic_input_through_derivatives_is_exact(make_fmu, beta: float, h: float) -> None:  # noqa: ANN001
    n = 300
    out, ref = drive(make_fmu("controller"), beta, h, n, with_derivatives=True)
    scale_s = max(np.max(np.abs(exact(ref, t)[0])) for t, _ in out)
    scale_Z = max(np.max(np.abs(exact(ref, t)[1])) for t, _ in out[1:])
    for t, got in out:
        s_hat, Z = exact(ref, t)
        assert np.max(np.abs(got[:2] - s_hat)) <= 1e-9 * scale_s, (t, got[:2], s_hat)
        assert np.max(np.abs(got[2:] - Z)) <= 1e-9 * scale_Z + 1e-15, (t, got[2:], Z)


def test_held_inputs_miss_the_cubic(make_fmu) -> None:  # noqa: ANN001
    """The same run without derivatives is the sampled-and-held observer: visibly different,
    so the test above does test the derivatives."""
    out, ref = drive(make_fmu("controller"), 2.0, 1e-3, 300, with_derivatives=False)
    t, got = out[-1]
    s_hat, _ = exact(ref, t)
    assert np.max(np.abs(got[:2] - s_hat)) > 1e-4 * np.max(np.abs(s_hat))


def test_derivatives_last_one_step_and_bad_ones_are_refused(make_fmu) -> None:  # noqa: ANN001
    f = make_fmu("controller")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.slave.exitInitializationMode()
    q1 = f.vr["q[1]"]
    for vr, order, value, what in [(f.vr["I_P[1]"], 1, 1.0, "I_P[1] takes no derivatives"),
                                   (q1, 4, 1.0, "order 4"), (q1, 0, 1.0, "order 0"),
                                   (q1, 1, math.nan, "not finite")]:
        with pytest.raises(Exception):
            f.slave.setRealInputDerivatives([q1, vr], [1, order], [7.0, value])
        assert any(what in m for m in f.messages(3)), (what, f.messages(3)[-1])
    # refused calls took nothing, and an accepted derivative acts on one step only
    twin = make_fmu("controller", name="twin")
    twin.slave.setupExperiment(startTime=0.0)
    twin.slave.enterInitializationMode()
    twin.slave.exitInitializationMode()
    for g in (f, twin):
        g.slave.doStep(0.0, 1e-4)
    assert f.get(["int_s_hat[1]", "s_hat[1]"]) == twin.get(["int_s_hat[1]", "s_hat[1]"])
    f.slave.setRealInputDerivatives([q1], [1], [2.0])
    f.slave.doStep(1e-4, 1e-4)
    twin.slave.doStep(1e-4, 1e-4)
    assert f.get(["int_s_hat[1]"]) != twin.get(["int_s_hat[1]"])
