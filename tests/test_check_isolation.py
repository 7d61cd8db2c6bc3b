"""Every check can fail on its own: for each one, synthetic results that only it rejects, and a
passing twin just inside its criterion (so that loosening or disabling any one check fails here).

The results are made up, not simulated: q_tilde(t) is written down (an exponential decay for
q_tilde(0) = [5, -5] deg, a bump of chosen peak for q_tilde(0) = 0), the monolithic reference is
q_tilde / (1 + r) for a chosen relative deviation r, and the gains are the design's (so that
Theorem 2's hypotheses hold) unless a test changes one. The plant is Section IV's true plant.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from harness import cli
from harness.paper import checks, theorem2
from harness.tools import design
from harness.output.results import COLUMNS, Case, Results
from harness.system.trajectory import ExponentialTrajectory
from textbook import PAPER_TRUE

ROOT = Path(__file__).resolve().parents[1]
DEG = math.pi / 180
T = 2.0
N = 4001
TRAJ_SPEC = {"type": "exponential", "q_d0": list(np.radians([60.0, -45.0])), "q_f": list(np.radians([80.0, -25.0])),
             "a": 2.0, "q_d0_deg": [60.0, -45.0], "q_f_deg": [80.0, -25.0]}
TRAJ = ExponentialTrajectory(np.radians([60.0, -45.0]), np.radians([80.0, -25.0]), 2.0)
QT0 = np.radians([5.0, -5.0])
ZERO_DIR = np.array([1.0, 0.5]) / math.hypot(1.0, 0.5)
P_ZERO = math.radians(0.04)    # peak of ||q_tilde|| at the smallest beta, q_tilde(0) = 0
T_PEAK = 0.3


def controller_defaults(margin: float = 0.1) -> dict[str, float]:
    """The controller FMU's start values with the designed gains for this reference and T."""
    ctrl = design.fmu_start_values(ROOT / "dist" / "oya_controller.fmu")
    inputs = {"plant": dict(PAPER_TRUE), "controller": ctrl, "trajectory": TRAJ, "T": T, "betas": [2.0],
              "errors": [("caption", QT0, np.zeros(2)), ("zero", np.zeros(2), np.zeros(2))]}
    gains, _ = design.design_gains(inputs, margin)
    return {**ctrl, **gains}


CTRL = controller_defaults()


def case(name: str, group: str, beta: float, qt: np.ndarray, ctrl: dict[str, float], qt0: np.ndarray) -> Case:
    t = np.linspace(0.0, T, N)
    qd, qdd = TRAJ.evaluate(t)
    data = {c: np.zeros(N) for c in COLUMNS}
    decay = np.exp(-t / 0.01)   # an electrical transient: u_P, I_P
    data.update({"u_P[1]": 100.0 * decay + 10.0, "u_P[2]": -50.0 * decay + 5.0, "I_P[1]": 3.0 * decay + 1.0,
                 "I_P[2]": 2.0 - decay})
    data.update({"t": t, "q_d[1]": qd[:, 0], "q_d[2]": qd[:, 1], "q_d_dot[1]": qdd[:, 0], "q_d_dot[2]": qdd[:, 1],
                 "q[1]": qd[:, 0] + qt[:, 0], "q[2]": qd[:, 1] + qt[:, 1], "q_tilde_norm": np.linalg.norm(qt, axis=1)})
    n = data["q_tilde_norm"]
    k = int(np.argmax(n))
    ex = {"max_q_tilde_norm": float(n[k]), "t_max_q_tilde_norm": float(t[k]), "q_tilde_norm_T": float(n[-1]),
          "peak_abs_u_P": [1.0, 1.0], "peak_abs_I_P": [1.0, 1.0]}
    q0 = (qd[0] + qt0).tolist()
    return Case(name=name, beta=beta, q_tilde0_deg=list(qt0 / DEG), h=1e-6, h_lim=2e-6, n_steps=1, T=T, wall_s=0.0,
                csv="-", plant_parameters={**PAPER_TRUE, "q0[1]": q0[0], "q0[2]": q0[1]},
                controller_parameters={**ctrl, "beta": beta}, q0=q0, q_d0=qd[0].tolist(), trajectory=TRAJ_SPEC,
                extrema=ex, group=group, _data=data)


def make(betas: tuple[float, ...] = (2.0, 4.0), *, gamma_0: float | None = None, zero_peaks: dict[float, float] | None = None,
         end_ratio: dict[float, float] | None = None, bump: float = 0.0, ctrl: dict[str, float] | None = None) -> Results:
    """Synthetic results. zero_peaks: peak of the q_tilde(0) = 0 case per beta (default: falling
    like 1/beta, so delta_beta falls too); end_ratio: ||q_tilde(T)|| / ||q_tilde(0)|| of the
    caption case per beta (default 0.05); bump: a late rise of the caption case at the largest
    beta (the last tenth's max over the tenth before it)."""
    ctrl = dict(CTRL if ctrl is None else ctrl)
    if gamma_0 is not None:
        ctrl["gamma_0"] = gamma_0
    t = np.linspace(0.0, T, N)
    cases = []
    for b in betas:
        r = (end_ratio or {}).get(b, 0.05)
        qt = np.outer(np.exp(math.log(r) * t / T), QT0)
        if bump and b == max(betas):
            # a bump in the last tenth to bump x the max of the tenth before it
            before = float(np.linalg.norm(qt[(t >= 0.8 * T) & (t < 0.9 * T)], axis=1).max())
            at = 0.95 * T
            base = float(np.linalg.norm(qt[np.argmin(abs(t - at))]))
            qt = qt + np.outer(np.exp(-((t - at) / 0.01) ** 2) * (bump * before - base), QT0 / np.linalg.norm(QT0))
        cases.append(case(f"caption_beta{b:g}", "caption", b, qt, ctrl, QT0))
    for b in betas:
        p = (zero_peaks or {}).get(b, P_ZERO * min(betas) / b)
        shape = (t / T_PEAK) * np.exp(1.0 - t / T_PEAK)
        cases.append(case(f"zero_beta{b:g}", "zero", b, np.outer(p * shape, ZERO_DIR), ctrl, np.zeros(2)))
    return Results(path=Path("synthetic"), scenario={"name": "synthetic"}, cases=cases, summary={})


@pytest.fixture
def mono(monkeypatch: pytest.MonkeyPatch) -> dict[str, float]:
    """The monolithic reference: q_tilde / (1 + r[case]) (r = 0.5 % unless set); u_P, I_P
    divided by 1 + r[(case, signal)] on the window (r[(case, signal, "from")], 10 times later)
    or everywhere (2 % unless set); r[(case, "abs")]: the reference's u_P[1] on [0.5, 0.6] s is
    |u_P[1]| of the co-simulation."""
    from harness.paper import monolithic
    r: dict[Any, Any] = {}

    def fake(c: Any, t: np.ndarray) -> dict[str, np.ndarray]:
        d = c.data
        qt = np.column_stack([d["q[1]"] - d["q_d[1]"], d["q[2]"] - d["q_d[2]"]])
        out = {"q_tilde": qt / (1 + r.get(c.name, 0.005))}
        for base in ("u_P", "I_P"):
            cols = []
            for i in (1, 2):
                name = f"{base}[{i}]"
                x = np.asarray(d[name], dtype=float).copy()
                a = r.get((c.name, name, "from"))
                w = np.ones(t.size, dtype=bool) if a is None else (t >= a) & (t <= 10 * a)
                x[w] = x[w] / (1 + r.get((c.name, name), 0.02))
                cols.append(x)
            out[base] = np.column_stack(cols)
        if r.get((c.name, "abs")):
            w = (t >= 0.5) & (t <= 0.6)
            out["u_P"][w, 0] = np.abs(out["u_P"][w, 0])
        return out

    monkeypatch.setattr(monolithic, "simulate_case", fake)
    return r


def failing(results: Results) -> list[str]:
    return [c.name for c in checks.run_checks(results) if not c.passed]


def test_the_synthetic_results_pass_every_check(mono: dict[str, float]) -> None:
    got = checks.run_checks(make())
    assert [c.name for c in got if not c.passed] == []
    assert cli.verdict(got, None, require_guarantee=True) == 0


@pytest.mark.parametrize("gamma_0, fails", [(1.26, False), (1.24, True)])
def test_preconditions_sqrt_5_over_gamma_0(mono: dict[str, float], gamma_0: float, fails: bool) -> None:
    """(39): beta = 2 > sqrt(5/1.26) = 1.992 passes, beta = 2 > sqrt(5/1.24) = 2.008 fails."""
    assert failing(make(gamma_0=gamma_0)) == (["preconditions (39)"] if fails else [])


@pytest.mark.parametrize("beta, fails", [(2.0, False), (1.99, True)])
def test_preconditions_beta_at_least_2(mono: dict[str, float], beta: float, fails: bool) -> None:
    assert failing(make((beta, 4.0), gamma_0=5.0)) == (["preconditions (39)"] if fails else [])


@pytest.mark.parametrize("growth, fails", [(1.03, False), (1.07, True)])
def test_bound_40_delta_must_not_grow(mono: dict[str, float], growth: float, fails: bool) -> None:
    """delta_beta = beta eps_q max ||q_tilde||^2 (V(0) = 0): delta_4 = growth x delta_2 with
    max ||q_tilde|| still falling (Remark 2 passes); the criterion allows 5 % (+ a 1e-3 deg term)."""
    p4 = P_ZERO * math.sqrt(growth * 2.0 / 4.0)
    assert p4 < P_ZERO
    assert failing(make(zero_peaks={2.0: P_ZERO, 4.0: p4})) == (["bound (40)"] if fails else [])


@pytest.mark.parametrize("factor, fails", [(1 - 1e-9, False), (1.0, True)])
def test_remark_2_peaks_must_fall_strictly(mono: dict[str, float], factor: float, fails: bool) -> None:
    """betas 2 and 2.04: equal peaks (delta grows by 2 %, inside the bound's 5 %) fail Remark 2 alone."""
    got = failing(make((2.0, 2.04), zero_peaks={2.0: P_ZERO, 2.04: P_ZERO * factor}))
    assert got == (["Remark 2"] if fails else [])


@pytest.mark.parametrize("ratio, fails", [(0.099, False), (0.101, True)])
def test_corollary_1_end_fraction(mono: dict[str, float], ratio: float, fails: bool) -> None:
    assert failing(make(end_ratio={4.0: ratio})) == (["Corollary 1"] if fails else [])


@pytest.mark.parametrize("bump, fails", [(0.999, False), (1.001, True)])
def test_corollary_1_still_decreasing(mono: dict[str, float], bump: float, fails: bool) -> None:
    assert failing(make(bump=bump)) == (["Corollary 1"] if fails else [])


@pytest.mark.parametrize("r, fails", [(0.0099, False), (0.0101, True)])
def test_monolithic_agreement_one_percent(mono: dict[str, float], r: float, fails: bool) -> None:
    mono["zero_beta4"] = r
    assert failing(make()) == (["monolithic agreement"] if fails else [])


@pytest.mark.parametrize("signal", ["u_P[2]", "I_P[1]"])
@pytest.mark.parametrize("window", [1e-4, 1e-2, 1.0])
@pytest.mark.parametrize("r, fails", [(0.0495, False), (0.0505, True)])
def test_monolithic_agreement_electrical_five_percent_per_window(mono: dict, signal: str, window: float,
                                                                  r: float, fails: bool) -> None:
    """A deviation r of one signal in one decade window only (the last one ends at T = 2 s):
    the electrical check alone rejects it above 5 % of the window's largest |value|."""
    mono[("caption_beta4", signal, "from")] = window
    mono[("caption_beta4", signal)] = r
    # err / max|x_mono| on the window = r (x_mono = x / (1 + r)); at the window's edges both apply
    assert failing(make()) == (["monolithic agreement, electrical"] if fails else [])


@pytest.mark.parametrize("reference_alternates, fails", [(False, True), (True, False)])
def test_monolithic_agreement_electrical_sign_alternation(mono: dict, reference_alternates: bool,
                                                         fails: bool) -> None:
    """u_P[1] of the co-simulation alternates in sign from row to row over [0.5, 0.6] s at 1 % of
    the window's largest |value| (so inside 5 % of the monolithic solution): rejected when the
    monolithic u_P[1] does not alternate there (it is |u_P[1]|), accepted when it does too."""
    c = make()
    d = next(x for x in c.cases if x.name == "caption_beta4").data
    t = d["t"]
    w = np.flatnonzero((t >= 0.5) & (t <= 0.6))
    u = np.asarray(d["u_P[1]"], dtype=float).copy()
    u[w] = 0.1 * (-1.0) ** np.arange(w.size)   # u_P[1] is about 10 V on [0.1, 1] s
    d["u_P[1]"] = u
    mono[("caption_beta4", "u_P[1]")] = 0.0
    mono[("caption_beta4", "abs")] = not reference_alternates
    assert failing(c) == (["monolithic agreement, electrical"] if fails else [])


def _default_required(ctrl: dict[str, float], gain: str) -> float:
    rows = theorem2.hypothesis_rows(theorem2.all_constants(PAPER_TRUE, ctrl, TRAJ, T), ctrl,
                                    [("caption", QT0, np.zeros(2))])
    return next(r["required"] for r in rows if r["gain"] == gain and r["default"])


@pytest.mark.parametrize("gain", ["gamma_I4", "gamma_s4", "gamma_e1"])
@pytest.mark.parametrize("factor, fails", [(1.0, False), (1 - 1e-6, True)])
def test_hypotheses_each_gain_at_its_requirement(mono: dict[str, float], gain: str, factor: float, fails: bool) -> None:
    """The design with margin 0 sits on its requirements: it passes; one gain a hair below its
    default-reading requirement fails the hypotheses check alone, and only --require-guarantee
    makes that exit 1."""
    ctrl = controller_defaults(margin=0.0)
    ctrl[gain] = _default_required(ctrl, gain) * factor
    got = checks.run_checks(make(ctrl=ctrl))
    assert [c.name for c in got if not c.passed] == (["Theorem 2 hypotheses (35)-(38)"] if fails else [])
    assert cli.verdict(got, None) == 0
    assert cli.verdict(got, None, require_guarantee=True) == (1 if fails else 0)
    bound_row = next(c for c in got if c.name == "bound (40)")
    assert bound_row.detail.startswith("observed on these runs, not guaranteed" if fails else "guaranteed by Theorem 2")
