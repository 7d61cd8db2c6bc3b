"""The controller FMU: the observer-based robust controller of
Oya, Su, Kobayashi (2004), observer (15), gains (29), control law (30).

Expected values come from harness/paper/oya_reference.py (a transcription of the paper in numpy and
`decimal`, in the observer's original coordinates, written independently of the C code) or from
hand arithmetic written out below; never from the FMU itself.

Relative errors of a signal over a run are measured as max_k |x_k - x_ref_k| / max_k |x_ref_k|
(a signal that crosses zero has no pointwise relative error).

The FMI behaviour the controller shares with the plant (validation by two tools, call sequence,
reset, FMU state in and out of process, two instances, NaN/inf refused for every parameter and
input, ...) is in test_fmi_conformance.py.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import pytest
import scipy.integrate

from fmi_raw import expect_error, mentions
from harness.system.fmu import Fmu
from harness.paper.oya_reference import (GE_NAMES, GI_NAMES, GS_NAMES, HighPrecisionObserver, OyaReference,
                                   gains_29, mass_matrix_hat, rho_Pm)

MakeFmu = Callable[..., Fmu]
Vec = Sequence[float]

U_P = ["u_P[1]", "u_P[2]"]
S_HAT = ["s_hat[1]", "s_hat[2]"]
CALCULATED = ["gamma_s", "gamma_e", "gamma_I", "rho_Pm_hat", "Gamma_I[1]", "Gamma_I[2]"]
DEG = math.pi / 180.0
EPS = float(np.finfo(float).eps)
# Section IV: q(0) = [65, -40] deg, q_d(0) = [60, -45] deg
Q0 = np.array([65.0, -40.0]) * DEG
QD0 = np.array([60.0, -45.0]) * DEG
ZERO = np.zeros(2)
SECTION_IV = {"gamma_0": 1.3, "gamma_s1": 63.0, "gamma_s2": 15.0, "gamma_s3": 85.0, "gamma_s4": 210.0,
              "gamma_e1": 3.4, "gamma_e2": 0.11, "gamma_e3": 12.0, "gamma_e4": 3.1, "gamma_e5": 150.0,
              "gamma_I1": 1.7, "gamma_I2": 1.3e-3, "gamma_I3": 7.6e-3, "gamma_I4": 2.5e-2, "gamma_I5": 0.39}


# ------------------------------------------------------------------ helpers

def input_values(q: Vec, I_P: Vec, q_d: Vec, q_d_dot: Vec) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, v in (("q", q), ("I_P", I_P), ("q_d", q_d), ("q_d_dot", q_d_dot)):
        out[f"{name}[1]"], out[f"{name}[2]"] = float(v[0]), float(v[1])
    return out


def outputs(f: Fmu) -> tuple[np.ndarray, np.ndarray]:
    v = np.array(f.get(U_P + S_HAT))
    return v[:2], v[2:]


def rtol_15(ref: OyaReference) -> float:
    """Round-off of (15) written as printed: s_hat = (c + 1) q_tilde + s_e, c = (gamma_e + 1)/beta,
    adds terms c times larger than the result. Tests of the formulas allow this much; the
    precision test below demands more."""
    return 8.0 * EPS * (ref.c + 1.0)


def rel_err(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


class Twin:
    """The FMU and the reference, initialised and driven with the same held inputs.

    The reference's observer state is the exact solution of (15) in `decimal` (50 digits),
    the control law (30) is the numpy one of OyaReference."""

    def __init__(self, f: Fmu, overrides: dict[str, float], q0: Vec, I_P0: Vec, qd0: Vec,
                 qdd0: Vec = (0.0, 0.0)) -> None:
        self.f = f
        self.params = {**f.start_values(), **overrides}
        self.ref = OyaReference(self.params)
        self.hp = [HighPrecisionObserver(self.params) for _ in range(2)]
        if overrides:
            f.set(overrides)
        f.slave.setupExperiment(startTime=0.0)
        f.slave.enterInitializationMode()
        f.set(input_values(q0, I_P0, qd0, qdd0))
        f.slave.exitInitializationMode()
        self.ref.initial_state(q0, qd0, I_P0)
        for i in range(2):
            self.hp[i].start(float(q0[i]) - float(qd0[i]))
        self.inputs = [np.array(v, dtype=float) for v in (q0, I_P0, qd0, qdd0)]
        self.t = 0.0

    @property
    def q_tilde(self) -> np.ndarray:
        return self.inputs[0] - self.inputs[2]

    def set_inputs(self, q: Vec, I_P: Vec, q_d: Vec, q_d_dot: Vec) -> None:
        self.inputs = [np.array(v, dtype=float) for v in (q, I_P, q_d, q_d_dot)]
        self.f.set(input_values(q, I_P, q_d, q_d_dot))

    def reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u_P, s_hat, Z, terms of u_P) of the reference at the current inputs."""
        q, I_P, _, qdd = self.inputs
        qt = self.q_tilde
        s_hat = np.array([float(self.hp[i].s_hat(float(qt[i]))) for i in range(2)])
        Z = np.array([float(self.hp[i].Z) for i in range(2)])
        terms = self.ref.law_terms(s_hat, Z, q, I_P, qdd)
        return terms.sum(axis=0), s_hat, Z, terms

    def infer_Z(self, u_P: np.ndarray, s_hat: np.ndarray, terms: np.ndarray) -> np.ndarray:
        """The integral of s_hat that the FMU's u_P implies, given the other terms of (30)."""
        k = -self.ref.beta * self.ref.gamma_s * self.ref.Gamma_I
        return (u_P - terms[1:].sum(axis=0)) / k - s_hat

    def step(self, h: float) -> None:
        self.f.slave.doStep(self.t, h)
        qt = self.q_tilde
        for i in range(2):
            self.hp[i].step(float(qt[i]), h)
        self.t += h


def random_design(rng: np.random.Generator, base: dict[str, float]) -> dict[str, float]:
    """Random design parameters and nominal values around the defaults, different per joint."""
    out = {"beta": float(rng.uniform(1.0, 12.0)), "gamma_0": float(rng.uniform(0.5, 3.0))}
    for n in GS_NAMES + GE_NAMES + GI_NAMES:
        out[n] = base[n] * float(rng.uniform(0.5, 1.5))
    out["rho_l"] = 0.0 if rng.random() < 0.5 else float(rng.uniform(1e-3, 2e-2))
    for n in ("u_bar[1]", "u_bar[2]"):
        out[n] = float(rng.uniform(-50.0, 50.0))
    for n, v in base.items():
        if n.endswith("_hat") or "_hat[" in n:
            out[n] = v * float(rng.uniform(0.7, 1.3))
    return out


def random_inputs(rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    q = Q0 + rng.uniform(-0.4, 0.4, 2)
    q_d = QD0 + rng.uniform(-0.4, 0.4, 2)
    return q, rng.uniform(-30.0, 30.0, 2), q_d, rng.uniform(-2.0, 2.0, 2)


def log_uniform_steps(rng: np.random.Generator, n: int) -> np.ndarray:
    return 10.0 ** rng.uniform(-7.0, -3.0, n)


# ------------------------------------------------------------------ (1) model structure


def test_model_structure_declares_the_real_feedthrough(make_fmu: MakeFmu) -> None:
    """ModelStructure: u_P depends on every input, s_hat on q and q_d only; and the FMU's outputs
    do change with exactly those inputs (at a communication point after some steps)."""
    f = make_fmu("controller")
    md = f.model_description
    declared = {o.variable.name: sorted(d.name for d in o.dependencies) for o in md.outputs}
    inputs = sorted(v.name for v in f.variables("input"))
    assert declared == {"u_P[1]": inputs, "u_P[2]": inputs,
                        "s_hat[1]": ["q[1]", "q[2]", "q_d[1]", "q_d[2]"],
                        "s_hat[2]": ["q[1]", "q[2]", "q_d[1]", "q_d[2]"],
                        "int_s_hat[1]": [], "int_s_hat[2]": []}
    twin = Twin(f, {}, Q0, [1.0, 2.0], QD0)
    rng = np.random.default_rng(21)
    for h in log_uniform_steps(rng, 5):
        twin.set_inputs(*random_inputs(rng))
        twin.step(float(h))
    base = dict(zip(U_P + S_HAT, f.get(U_P + S_HAT)))
    for name in inputs:
        (old,) = f.get([name])
        f.set({name: old + 0.01})
        now = dict(zip(U_P + S_HAT, f.get(U_P + S_HAT)))
        f.set({name: old})
        changed = sorted(o for o in now if now[o] != base[o])
        # (15) and (30) act joint by joint, except the gravity term: g_hat(q) couples the joints
        j = name[-2]
        expected = {"q": [f"s_hat[{j}]", "u_P[1]", "u_P[2]"], "q_d": [f"s_hat[{j}]", f"u_P[{j}]"],
                    "I_P": [f"u_P[{j}]"], "q_d_dot": [f"u_P[{j}]"]}[name[:-3]]
        assert changed == sorted(expected), (name, changed)


# ------------------------------------------------------------------ (2) equations vs transcription

# The gains (29) with Section IV's values and rho_l = ||L_hat|| = 5.2e-3, by hand:
# beta = 2:  gamma_s = 63*1.3*4 + 15*1.3*2 + 85*2 + 210 = 327.6 + 39 + 170 + 210 = 746.6
#            gamma_e = 3.4*746.6 + 0.11*1.3*4 + 12*1.3*2 + 3.1*2 + 150
#                    = 2538.44 + 0.572 + 31.2 + 6.2 + 150 = 2726.412
#            gamma_I = 1.7*746.6 + 1.3e-3*2726.412 + 7.6e-3*4 + 5.2e-3*2/4 + 2.5e-2 + 0.39/746.6^2
#                    = 1269.22 + 3.5443356 + 0.0304 + 0.0026 + 0.025 + 6.99663e-7 = 1272.82233630
# beta = 4:  gamma_s = 1310.4 + 78 + 340 + 210 = 1938.4
#            gamma_e = 6590.56 + 2.288 + 62.4 + 12.4 + 150 = 6817.648
#            gamma_I = 3295.28 + 8.8629424 + 0.1216 + 0.0052 + 0.025 + 1.03797e-7 = 3304.29474250
# beta = 10: gamma_s = 8190 + 195 + 850 + 210 = 9445
#            gamma_e = 32113 + 14.3 + 156 + 31 + 150 = 32464.3
#            gamma_I = 16056.5 + 42.20359 + 0.76 + 0.013 + 0.025 + 4.37180e-9 = 16099.50159000
GAINS_29 = {2.0: (746.6, 2726.412, 1272.8223362996625),
            4.0: (1938.4, 6817.648, 3304.2947425037955),
            10.0: (9445.0, 32464.3, 16099.501590004373)}


@pytest.mark.parametrize("beta", sorted(GAINS_29))
def test_gains_29(make_fmu: MakeFmu, beta: float) -> None:
    f = make_fmu("controller")
    P = {**f.start_values(), "beta": beta}
    g = SECTION_IV
    mine = gains_29(beta, g["gamma_0"], [g[n] for n in GS_NAMES], [g[n] for n in GE_NAMES],
                    [g[n] for n in GI_NAMES], 5.2e-3)
    np.testing.assert_allclose(mine, GAINS_29[beta], rtol=1e-14)
    ref = OyaReference(P)  # the FMU's defaults: Section IV, rho_l = 0 -> max L_hat
    np.testing.assert_allclose([ref.gamma_s, ref.gamma_e, ref.gamma_I], GAINS_29[beta], rtol=1e-14)
    Twin(f, {"beta": beta}, Q0, ZERO, QD0)
    got = f.get(CALCULATED)
    np.testing.assert_allclose(got[:3], GAINS_29[beta], rtol=1e-14)
    np.testing.assert_allclose(got[3:], [ref.rho_Pm_hat, *ref.Gamma_I], rtol=1e-12)


def test_current_loop_step_limit_matches_issue() -> None:
    """h_lim = (L/R) ln((gamma_I + R)/(gamma_I - R)): the largest hold time for which the
    sampled current loop L I' = -R I - gamma_I I_held is stable, with the TRUE L = 6.24e-3 H,
    R = 2.4 Ohm: about 10 us at beta = 2, 4 us at 4, 0.8 us at 10."""
    L, R = 6.24e-3, 2.4
    for beta, expected in ((2.0, 1e-5), (4.0, 4e-6), (10.0, 8e-7)):
        gamma_I = GAINS_29[beta][2]
        h_lim = (L / R) * math.log((gamma_I + R) / (gamma_I - R))
        assert f"{h_lim:.0e}" == f"{expected:.0e}", (beta, h_lim)
        # the bound really is the stability limit of the sampled loop: pole a(h) = -1 there
        a = math.exp(-R * h_lim / L) - gamma_I / R * (1.0 - math.exp(-R * h_lim / L))
        assert a == pytest.approx(-1.0, abs=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_equations_agree_with_transcription(make_fmu: MakeFmu, seed: int) -> None:
    """Random design and nominal parameters, random held inputs and step sizes: u_P and s_hat
    of the FMU equal the transcription's to round-off, at every communication point."""
    rng = np.random.default_rng(1000 + seed)
    f = make_fmu("controller")
    overrides = random_design(rng, f.start_values())
    q0, I_P0, qd0, qdd0 = random_inputs(rng)
    twin = Twin(f, overrides, q0, I_P0, qd0, qdd0)
    ref = twin.ref
    np.testing.assert_allclose(f.get(CALCULATED[:3]), [ref.gamma_s, ref.gamma_e, ref.gamma_I], rtol=1e-14)
    np.testing.assert_allclose(f.get(CALCULATED[3:]), [ref.rho_Pm_hat, *ref.Gamma_I], rtol=1e-12)
    k = ref.beta * ref.gamma_s * ref.Gamma_I
    for h in log_uniform_steps(rng, 120):
        twin.set_inputs(*random_inputs(rng))
        u_f, s_f = outputs(f)
        u_r, s_r, Z_r, terms = twin.reference()
        # round-off scale: the magnitudes that (15) and (30) add up
        scale_s = np.abs(s_r) + (ref.c + 1.0) * np.abs(twin.q_tilde) + np.abs(Z_r)
        scale_u = np.abs(terms).sum(axis=0) + k * scale_s
        assert np.all(np.abs(s_f - s_r) <= 1e-12 * scale_s), (s_f, s_r)
        assert np.all(np.abs(u_f - u_r) <= 1e-12 * scale_u), (u_f, u_r)
        twin.step(float(h))


# ------------------------------------------------------------------ (3) output at t = 0

@pytest.mark.parametrize("beta", [2.0, 10.0])
@pytest.mark.parametrize("qt0_deg", [(5.0, 5.0), (5.0, -5.0)])
def test_output_at_t0(make_fmu: MakeFmu, beta: float, qt0_deg: tuple[float, float]) -> None:
    """u_P(0) = -beta gamma_s Gamma_I q_tilde(0) + u_bar: s_hat(0) = q_tilde(0), integral 0,
    g_hat(q(0)) = 0, I(0) = 0, q_d_dot(0) = 0; in initialisation mode and after it."""
    f = make_fmu("controller")
    qd0 = Q0 - np.array(qt0_deg) * DEG
    qt0 = Q0 - qd0  # q_tilde(0) as the FMU sees it
    u_bar = np.array([37.5, -12.25])
    I_P0 = np.array([3.2, -1.1])
    P = {**f.start_values(), "beta": beta, "u_bar[1]": u_bar[0], "u_bar[2]": u_bar[1]}
    ref = OyaReference(P)
    expected = -ref.beta * ref.gamma_s * ref.Gamma_I * qt0 + u_bar
    f.set({"beta": beta, "u_bar[1]": u_bar[0], "u_bar[2]": u_bar[1]})
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    f.set(input_values(Q0, I_P0, qd0, ZERO))
    for in_init_mode in (True, False):
        if not in_init_mode:
            f.slave.exitInitializationMode()
        u, s = outputs(f)
        np.testing.assert_allclose(s, qt0, rtol=rtol_15(ref))
        np.testing.assert_allclose(u, expected, rtol=rtol_15(ref) + 1e-14)


# ------------------------------------------------------------------ (4) observer and integral

def q_tilde_samples(signal: str, t: np.ndarray) -> np.ndarray:
    """q_tilde at the communication points t (rows: joints): a ramp of fixed slope, or a sine
    with 2.5 periods over the run."""
    qt0 = np.array([5.0, -5.0]) * DEG
    if signal == "ramp":
        return qt0[:, None] + np.array([0.4, -0.25])[:, None] * t[None, :]
    w = 2.0 * math.pi * 2.5 / t[-1]
    return qt0[:, None] + np.array([0.05, 0.03])[:, None] * np.sin(w * t[None, :] + np.array([0.0, 1.0])[:, None])


def observer_run(make_fmu: MakeFmu, beta: float, steps: np.ndarray, signal: str,
                 drive: str) -> dict[str, float]:
    """Feed the FMU q_tilde samples held over each step (through q_d with q fixed, or through q
    with q_d fixed); return the relative errors of s_hat, of the integral of s_hat (inferred from
    u_P) and of u_P against the exact solution of (15), in decimal arithmetic."""
    f = make_fmu("controller")
    t = np.concatenate([[0.0], np.cumsum(steps)])
    qt = q_tilde_samples(signal, t)

    def inputs(k: int) -> tuple[np.ndarray, ...]:
        if drive == "q_d":
            return Q0, ZERO, Q0 - qt[:, k], ZERO
        return QD0 + qt[:, k], ZERO, QD0, ZERO

    twin = Twin(f, {"beta": beta}, *inputs(0))
    rows = []
    for k in range(len(t)):
        if k > 0:
            twin.set_inputs(*inputs(k))
        u_f, s_f = outputs(f)
        u_r, s_r, Z_r, terms = twin.reference()
        rows.append(np.concatenate([u_f, s_f, twin.infer_Z(u_f, s_f, terms), u_r, s_r, Z_r]))
        if k < len(steps):
            twin.step(float(steps[k]))
    a = np.array(rows)
    Z_max = np.max(np.abs(a[:, 10:12]))
    return {"u_P": rel_err(a[:, 0:2], a[:, 6:8]), "s_hat": rel_err(a[:, 2:4], a[:, 8:10]),
            "Z": rel_err(a[:, 4:6], a[:, 10:12]),
            # how finely u_P (a multiple of s_hat + Z) resolves Z: its round-off, relative to max |Z|
            "Z_resolution": EPS * float(np.max(np.abs(a[:, 8:10] + a[:, 10:12]))) / Z_max}


@pytest.mark.parametrize("beta", [2.0, 20.0])
@pytest.mark.parametrize("h", [1e-7, 1e-5, 1e-3, "log-uniform"])
@pytest.mark.parametrize("signal,drive", [("ramp", "q_d"), ("sine", "q")])
def test_observer_matches_exact_solution(make_fmu: MakeFmu, beta: float, h: float | str, signal: str,
                                         drive: str) -> None:
    n = 2000
    steps = log_uniform_steps(np.random.default_rng(7), n) if h == "log-uniform" else np.full(n, float(h))
    err = observer_run(make_fmu, beta, steps, signal, drive)
    assert err["s_hat"] <= 1e-9 and err["Z"] <= 1e-9 and err["u_P"] <= 1e-9, err


@pytest.mark.parametrize("beta", [10.0, 20.0])
@pytest.mark.parametrize("h", [1e-7, 1e-3])
@pytest.mark.parametrize("signal", ["ramp", "sine"])
def test_observer_keeps_precision_at_large_beta(make_fmu: MakeFmu, beta: float, h: float, signal: str) -> None:
    """The state coordinates of the C keep round-off level precision at large beta: s_hat and
    its integral agree with the 50-digit exact solution far better than the acceptance's 1e-9.
    (A formulation in the original coordinates, s_hat = (c + 1) q_tilde + s_e, c ~ 6e3 at beta = 20,
    loses about log10(c) digits: see the report.)"""
    err = observer_run(make_fmu, beta, np.full(3000, h), signal, "q_d")
    assert err["s_hat"] <= 4e-14 and err["u_P"] <= 4e-14, err
    assert err["Z"] <= 1e-13 + 16.0 * err["Z_resolution"], err



# ------------------------------------------------------------------ (5) bad input, initialisation

NON_POSITIVE = ([("beta", 0.0), ("beta", -2.0), ("gamma_0", 0.0), ("gamma_0", -1.3)]
                + [(n, 0.0) for n in GS_NAMES + GE_NAMES + GI_NAMES]
                + [(n, -1.0) for n in ("gamma_s2", "gamma_e4", "gamma_I5")]
                + [("m1_hat", 0.0), ("m2_hat", 0.0), ("m1_hat", -1.0), ("m_e_hat", -1.0),
                   ("I1_hat", -0.1), ("J_hat[2]", -1.0), ("l1_hat", 0.0), ("l2_hat", -1.0),
                   ("L_hat[1]", 0.0), ("L_hat[2]", -5.2e-3), ("R_hat[1]", 0.0), ("R_hat[2]", -2.0),
                   ("K_PN_hat[1]", 0.0), ("K_PN_hat[2]", -28.8), ("rho_l", -1e-3)])


@pytest.mark.parametrize("in_init_mode", [False, True])
def test_non_positive_parameters_are_refused(make_fmu: MakeFmu, in_init_mode: bool) -> None:
    f = make_fmu("controller")
    start = f.start_values()
    if in_init_mode:
        f.slave.setupExperiment(startTime=0.0)
        f.slave.enterInitializationMode()
    for name, value in NON_POSITIVE:
        expect_error(f, lambda: f.set({name: value}), name)
    if not in_init_mode:
        f.slave.setupExperiment(startTime=0.0)
        f.slave.enterInitializationMode()
    # nothing was taken: the FMU initialises with the start values
    names = sorted({n for n, _ in NON_POSITIVE})
    assert f.get(names) == [start[n] for n in names]
    f.slave.exitInitializationMode()


def test_singular_nominal_inertia_is_refused_at_initialisation(make_fmu: MakeFmu) -> None:
    """Each value is in range, but M_P_hat(q) is then singular (its (2,2) entry is 0)."""
    f = make_fmu("controller")
    f.set({"I2_hat": 0.0, "lc2_hat": 0.0, "m_e_hat": 0.0, "J_hat[2]": 0.0})
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    expect_error(f, f.slave.exitInitializationMode, "M_P_hat")


@pytest.mark.parametrize("beta,gamma_0,warned", [(1.5, 1.3, True), (2.0, 1.0, True), (1.99, 100.0, True),
                                                 (2.0, 1.3, False), (2.3, 1.0, False), (20.0, 1.3, False)])
def test_beta_outside_39_is_a_warning(make_fmu: MakeFmu, beta: float, gamma_0: float, warned: bool) -> None:
    """(39): beta >= 2 and beta > sqrt(5 / gamma_0). Outside it: allowed, with a warning."""
    f = make_fmu("controller")
    twin = Twin(f, {"beta": beta, "gamma_0": gamma_0}, Q0, ZERO, QD0)
    warnings = [r for r in f.log if r.status == 1]
    assert not [r for r in f.log if r.status > 1], f.log
    if warned:
        assert len(warnings) == 1 and "(39)" in warnings[0].message and mentions(warnings[0].message, "beta"), f.log
    else:
        assert warnings == [], f.log
    # the controller runs all the same
    np.testing.assert_allclose(outputs(f)[0], twin.reference()[0], rtol=rtol_15(twin.ref) + 1e-14)
    twin.step(1e-4)
    np.testing.assert_allclose(outputs(f)[0], twin.reference()[0], rtol=rtol_15(twin.ref) + 1e-13)


def test_outputs_follow_inputs_in_initialisation_mode(make_fmu: MakeFmu) -> None:
    """In initialisation mode the controller latches its inputs as q(0), I_P(0), q_tilde(0), so
    u_P = -beta gamma_s Gamma_I q_tilde + u_bar + K_e_hat q_d_dot, recomputed at every read."""
    f = make_fmu("controller")
    P = {**f.start_values(), "beta": 4.0, "u_bar[1]": 5.0, "u_bar[2]": -6.0}
    ref = OyaReference(P)
    f.set({"beta": 4.0, "u_bar[1]": 5.0, "u_bar[2]": -6.0})
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    rng = np.random.default_rng(11)
    for k in range(12):
        q, I_P, q_d, qdd = random_inputs(rng)
        f.set(input_values(q, I_P, q_d, qdd))
        for _ in range(2):  # two reads: the same
            check_latched_output(f, ref, q, I_P, q_d, qdd)
        # one input at a time
        for name, idx, v in (("q[2]", 0, q[1] + 0.01 * (k + 1)), ("q_d_dot[1]", 3, qdd[0] + 1.0)):
            f.set({name: float(v)})
            if idx == 0:
                q = np.array([q[0], v])
            else:
                qdd = np.array([v, qdd[1]])
            check_latched_output(f, ref, q, I_P, q_d, qdd)
    # a parameter set after reads in initialisation mode still counts: gains and u_P follow it
    f.set({"beta": 7.0})
    ref = OyaReference({**P, "beta": 7.0})
    np.testing.assert_allclose(f.get(CALCULATED[:3]), [ref.gamma_s, ref.gamma_e, ref.gamma_I], rtol=1e-14)
    check_latched_output(f, ref, q, I_P, q_d, qdd)
    f.slave.exitInitializationMode()
    check_latched_output(f, ref, q, I_P, q_d, qdd)


def check_latched_output(f: Fmu, ref: OyaReference, q: Vec, I_P: Vec, q_d: Vec, qdd: Vec) -> None:
    """Outputs right after latching q(0) = q, I_P(0) = I_P: s_hat = q_tilde exactly (15), Z = 0.
    (Not through ref.output: in float64, s_hat = (c + 1) q_tilde + s_e with s_e = -c q_tilde
    would lose log10(c) digits.)"""
    ref.initial_state(q, q_d, I_P)
    qt = np.asarray(q) - np.asarray(q_d)
    u, s = outputs(f)
    np.testing.assert_allclose(s, qt, rtol=rtol_15(ref))
    np.testing.assert_allclose(u, ref.law(qt, ZERO, q, I_P, qdd), rtol=rtol_15(ref) + 1e-14)


@pytest.mark.parametrize("after_steps", [0, 25])
def test_outputs_follow_inputs_set_several_times_at_one_instant(make_fmu: MakeFmu, after_steps: int) -> None:
    """At a communication point, each change of any input changes u_P at the next read, and u_P
    depends only on the last values (s_e is continuous; q_tilde jumps)."""
    f = make_fmu("controller")
    rng = np.random.default_rng(12 + after_steps)
    twin = Twin(f, {"beta": 6.0, "u_bar[1]": -2.0, "u_bar[2]": 9.0}, Q0, [2.0, -1.0], QD0, [0.1, -0.2])
    for h in log_uniform_steps(rng, after_steps):
        twin.set_inputs(*random_inputs(rng))
        twin.step(float(h))
    first = None
    for k in range(10):
        new = [v.copy() for v in random_inputs(rng)]
        for j in range(4):  # change the inputs one group at a time, reading after each
            ins = [new[i] if i <= j else twin.inputs[i] for i in range(4)]
            twin.set_inputs(*ins)
            u, s = outputs(f)
            u_r, s_r, _, terms = twin.reference()
            scale = np.abs(terms).sum(axis=0)
            assert np.all(np.abs(u - u_r) <= 1e-12 * scale), (k, j, u, u_r)
            np.testing.assert_allclose(s, s_r, rtol=1e-12, atol=1e-14)
        if first is None:
            first = ([v.copy() for v in twin.inputs], u.copy())
    twin.set_inputs(*first[0])
    assert np.allclose(outputs(f)[0], first[1], rtol=1e-13, atol=0.0)


# ------------------------------------------------------------------ the reference itself

@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_reference_rho_Pm_matches_closed_form(make_fmu: MakeFmu, seed: int | None) -> None:
    """M_P(q) of the two-link arm is affine in cos q2 and lambda_min is concave on symmetric
    matrices, so min over q of lambda_min(M_P) is at q2 = 0 or q2 = pi: the reference's numeric
    search (grid + Brent) must find that value."""
    f = make_fmu("controller")
    P = f.start_values()
    if seed is not None:
        P.update(random_design(np.random.default_rng(seed), P))
    ends = [np.linalg.eigvalsh(mass_matrix_hat(P, [0.3, q2]))[0] for q2 in (0.0, math.pi)]
    assert rho_Pm(P) == pytest.approx(min(ends), rel=1e-14)
    # and M_P_hat does not depend on q1
    np.testing.assert_allclose(mass_matrix_hat(P, [1.7, 0.4]), mass_matrix_hat(P, [-2.1, 0.4]), rtol=1e-14)


@pytest.mark.parametrize("beta", [2.0, 20.0])
def test_reference_ode_and_exact_step_agree(make_fmu: MakeFmu, beta: float) -> None:
    """The reference's ODE right-hand side, its Jacobians, its expm step and its decimal step
    describe the same system (so the harness can use the ODE form in a monolithic solve)."""
    f = make_fmu("controller")
    P = {**f.start_values(), "beta": beta}
    ref = OyaReference(P)
    x0 = ref.initial_state(Q0, QD0, ZERO)
    q, q_d = Q0 + [0.02, -0.01], QD0
    A, B = ref.state_matrix(), ref.input_matrix()
    np.testing.assert_allclose(ref.derivative(x0, q, q_d), A @ x0 + B @ (q - q_d), rtol=1e-12)
    h = 3.0 / ref.gamma_e
    sol = scipy.integrate.solve_ivp(lambda _t, x: ref.derivative(x, q, q_d), (0.0, h), x0, method="Radau",
                                    jac=lambda _t, _x: A, rtol=1e-12, atol=1e-14)
    x_ode = sol.y[:, -1]
    x_exp = ref.exact_step(x0, q - q_d, h)
    hp = [HighPrecisionObserver(P) for _ in range(2)]
    for i in range(2):
        hp[i].start(float(Q0[i] - QD0[i]))
        hp[i].step(float(q[i] - q_d[i]), h)
    x_hp = np.array([float(hp[0].s_e), float(hp[1].s_e), float(hp[0].Z), float(hp[1].Z)])
    np.testing.assert_allclose(x_exp, x_hp, rtol=1e-10, atol=1e-12 * np.abs(x0).max())
    np.testing.assert_allclose(x_ode, x_hp, rtol=1e-7, atol=1e-9 * np.abs(x0).max())
    s_ref = ref.s_hat(x_exp, q, q_d)
    np.testing.assert_allclose(s_ref, [float(hp[i].s_hat(float(q[i] - q_d[i]))) for i in range(2)],
                               rtol=1e-8)
