"""The checks of a co-simulation run against the paper's guarantees (what CI validation means).

Each check returns a `Check`; `run_checks` runs them all. Criteria (stated once, here):

- preconditions (39): beta >= 2 and beta > sqrt(5 / gamma_0) for every case.
- bound (40): per initial-error case, eps_q and V(0) from harness.paper.bound, and for each beta the
  smallest delta_beta that makes (40) hold at every recorded time. Pass when delta_beta does
  not grow with beta: for every beta,
      delta_beta <= (1 + DELTA_GROWTH_TOL) delta_first + eps_q beta Q_RES^2,
  delta_first being the delta of the smallest beta. The last term is a growth too small to see:
  it moves the bound's offset delta / (eps_q beta) by less than Q_RES^2, Q_RES = 1e-3 deg (with
  q_tilde(0) != 0, delta is zero up to round-off of order 1e-10 for every beta). Then one delta
  (the largest of them) serves every beta tried.
- Remark 2: in the case q_tilde(0) = 0, max ||q_tilde|| (over every step) strictly decreases as
  beta increases.
- Corollary 1: for every case, ||q_tilde(T)|| <= COROLLARY_FRACTION * max ||q_tilde|| and still
  decreasing: the max of ||q_tilde|| over the last tenth of the run is below the max over the
  tenth before it.
- Theorem 2 hypotheses (35)-(38): the gains against every constant of the proof
  (harness.paper.theorem2), one row per inequality and reading. It decides whether (40), Remark 2 and
  Corollary 1 are guaranteed or only observed; it decides the exit status only with
  --require-guarantee (kind "hypothesis").
- monolithic agreement: an independent stiff solution (harness.monolithic: CVODES, or Radau for
  a CSV trajectory, on one ODE of the symbolic plant and a separate Python transcription of the
  controller) matches the co-simulation: max_t |q_tilde_cosim(t) - q_tilde_mono(t)| <= MONO_TOL * max_t |q_tilde_mono|.
- monolithic agreement, electrical: the same solution's u_P[i] and I_P[i], window by window, the
  windows the decades [1e-4, 1e-3], [1e-3, 1e-2], ... up to T (the last one ends at T): in each,
  max |x_cosim - x_mono| <= ELEC_TOL * max |x_mono| (over the recorded rows in the window); and no
  sign alternation of u_P[i] over three consecutive recorded rows (+ - + or - + -) where the
  monolithic u_P[i] does not alternate there too.
"""
from __future__ import annotations

import math
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harness.output.drive import departures
from harness.paper import bound, theorem2

DELTA_GROWTH_TOL = 0.05
Q_RES = math.radians(1e-3)
COROLLARY_FRACTION = 0.1
MONO_TOL = 0.01
ELEC_TOL = 0.05
ELEC_FROM = 1e-4       # the first window's start (s)
ELECTRICAL = ("u_P[1]", "u_P[2]", "I_P[1]", "I_P[2]")


@dataclass
class Check:
    name: str
    passed: bool
    detail: str
    table: list[dict[str, Any]] | None = None
    curves: dict[str, Any] = field(default_factory=dict)
    applicable: bool = True  # False: the run has nothing this check can judge (passed is then True)
    kind: str = "observed"   # "observed": judged on the runs; "hypothesis": Theorem 2's (35)-(38)
    extra: dict[str, Any] = field(default_factory=dict)  # more fields for checks.json


def _qt(case) -> np.ndarray:  # noqa: ANN001 (results.Case)
    d = case.data
    return np.column_stack([d["q[1]"] - d["q_d[1]"], d["q[2]"] - d["q_d[2]"]])


def _group(cases: list) -> dict[tuple[float, ...], list]:
    groups: dict[tuple[float, ...], list] = defaultdict(list)
    for c in cases:
        groups[tuple(round(float(v), 9) for v in c.q_tilde0_deg)].append(c)
    return {k: sorted(v, key=lambda c: c.beta) for k, v in groups.items()}


def check_preconditions(results) -> Check:  # noqa: ANN001
    rows, ok = [], True
    for c in results.cases:
        g0 = float(c.controller_parameters["gamma_0"])
        lim = math.sqrt(5.0 / g0)
        good = c.beta >= 2.0 and c.beta > lim
        ok &= good
        rows.append({"case": c.name, "beta": c.beta, "sqrt(5/gamma_0)": lim, "holds": good})
    return Check("preconditions (39)", ok, "beta >= 2 and beta > sqrt(5/gamma_0) in every case", rows)


def rho_d1_of(case) -> float:  # noqa: ANN001
    """sup |q_d_dot| over the run, from the recorded reference velocity."""
    d = case.data
    return float(np.max(np.hypot(d["q_d_dot[1]"], d["q_d_dot[2]"])))


def bound_table(results) -> dict[tuple[float, ...], list[dict[str, Any]]]:  # noqa: ANN001
    out: dict[tuple[float, ...], list[dict[str, Any]]] = {}
    cache: dict[tuple, bound.BoundConstants] = {}
    for key, cases in _group(results.cases).items():
        rows = []
        for c in cases:
            plant = {k: float(v) for k, v in c.plant_parameters.items()}
            # the constants depend on the model's parameters and rho_d1, not on q0
            ck = (tuple(bound.model.param_vector(plant)), round(rho_d1_of(c), 12))
            if ck not in cache:
                cache[ck] = bound.bound_constants(plant, ck[1])
            consts = cache[ck]
            qt0 = np.radians(np.asarray(c.q_tilde0_deg, dtype=float))
            qdd0 = [float(c.data["q_d_dot[1]"][0]), float(c.data["q_d_dot[2]"][0])]
            V0 = bound.initial_lyapunov(plant, np.asarray(c.q0, dtype=float), qt0, consts, qdd0, c.beta)
            # the recorded rows and the exact peak over every step
            t = np.append(c.data["t"], c.extrema["t_max_q_tilde_norm"])
            n = np.append(c.data["q_tilde_norm"], c.extrema["max_q_tilde_norm"])
            delta = bound.smallest_delta(t, n, c.beta, consts.eps_q, V0)
            rows.append({"case": c.name, "beta": c.beta, "eps_q": consts.eps_q, "V0": V0,
                         "delta_beta": delta, "rho_d1": consts.rho_d1})
        out[key] = rows
    return out


def check_bound(results, table=None) -> Check:  # noqa: ANN001
    table = bound_table(results) if table is None else table
    ok, rows, notes = True, [], []
    curves: dict[str, np.ndarray] = {}
    by_name = {c.name: c for c in results.cases}
    for key, group in table.items():
        d_first = group[0]["delta_beta"]
        worst = max(r["delta_beta"] for r in group)
        for r in group:
            allowed = (1 + DELTA_GROWTH_TOL) * d_first + r["eps_q"] * r["beta"] * Q_RES**2
            good = r["delta_beta"] <= allowed
            ok &= good
            rows.append({**r, "q_tilde0_deg": list(key), "allowed": allowed, "no_growth": good})
            case = by_name[r["case"]]
            curves[case.name] = bound.bound_curve(case.data["t"], case.beta, r["eps_q"], r["V0"], worst)
        notes.append(f"q_tilde(0) = {list(key)} deg: delta = {worst:.4g} serves beta in "
                     f"{[r['beta'] for r in group]}")
    return Check("bound (40)", ok, "; ".join(notes), rows, curves={"bound": curves})


def check_remark2(results) -> Check:  # noqa: ANN001
    zero = [g for k, g in _group(results.cases).items() if all(abs(v) < 1e-12 for v in k)]
    if not zero or len(zero[0]) < 2:
        return Check("Remark 2", True, "not applicable: needs the case q_tilde(0) = 0 with two or more betas",
                     applicable=False)
    g = zero[0]
    peaks = [c.extrema["max_q_tilde_norm"] for c in g]
    ok = all(b < a for a, b in zip(peaks, peaks[1:]))
    rows = [{"case": c.name, "beta": c.beta, "max_q_tilde_norm_deg": math.degrees(p)} for c, p in zip(g, peaks)]
    return Check("Remark 2", ok, "with q_tilde(0) = 0, max ||q_tilde|| strictly decreases as beta grows", rows)


def check_corollary1(results) -> Check:  # noqa: ANN001
    ok, rows = True, []
    for c in results.cases:
        t = np.asarray(c.data["t"])
        n = np.asarray(c.data["q_tilde_norm"])
        T = float(c.T)
        last = n[t >= 0.9 * T]
        before = n[(t >= 0.8 * T) & (t < 0.9 * T)]
        peak = float(c.extrema["max_q_tilde_norm"])
        end = float(c.extrema["q_tilde_norm_T"])
        small = peak == 0.0 or end <= COROLLARY_FRACTION * peak
        decreasing = len(last) > 0 and len(before) > 0 and float(last.max()) < float(before.max())
        good = small and decreasing
        ok &= good
        rows.append({"case": c.name, "beta": c.beta, "q_tilde_T_over_max": end / peak if peak else 0.0,
                     "still_decreasing": decreasing, "holds": good})
    return Check("Corollary 1", ok,
                 f"||q_tilde(T)|| <= {COROLLARY_FRACTION} max ||q_tilde|| and still decreasing", rows)


def decade_windows(T: float, start: float = ELEC_FROM) -> list[tuple[float, float]]:
    """[start, 10 start], [10 start, 100 start], ... the last one ending at T."""
    edges = [start]
    while edges[-1] * 10.0 < T * (1.0 - 1e-9):
        edges.append(edges[-1] * 10.0)
    edges.append(T)
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def alternations(x: np.ndarray) -> np.ndarray:
    """The rows j where x changes sign from j - 1 to j and again from j to j + 1."""
    x = np.asarray(x, dtype=float)
    if x.size < 3:
        return np.zeros(x.size, dtype=bool)
    flip = x[1:] * x[:-1] < 0.0
    out = np.zeros(x.size, dtype=bool)
    out[1:-1] = flip[:-1] & flip[1:]
    return out


def electrical_rows(case, t: np.ndarray, sol: dict[str, np.ndarray]) -> list[dict[str, Any]]:  # noqa: ANN001
    """Per signal of ELECTRICAL and decade window: the largest error as a share of the window's
    largest |monolithic value|, and the sign alternations not in the monolithic solution."""
    rows = []
    T = float(case.T)
    for name in ELECTRICAL:
        base, i = name.split("[")
        ref = np.asarray(sol[base])[:, int(i[:-1]) - 1]
        got = np.asarray(case.data[name], dtype=float)
        alt = int(np.sum(alternations(got) & ~alternations(ref))) if base == "u_P" else 0
        for a, b in decade_windows(T):
            w = (t >= a) & (t <= b)
            if not w.any():
                continue
            scale = float(np.max(np.abs(ref[w])))
            err = float(np.max(np.abs(got[w] - ref[w])))
            rel = err / scale if scale > 0 else (0.0 if err == 0 else math.inf)
            rows.append({"case": case.name, "beta": case.beta, "signal": name, "from_s": a, "to_s": b,
                         "max_error": err, "max_abs_mono": scale, "relative": rel,
                         "alternations": alt, "agrees": rel <= ELEC_TOL and alt == 0})
    return rows


def _mono_case(case) -> dict[str, Any]:  # noqa: ANN001
    t = np.asarray(case.data["t"])
    if case.extra.get("drive"):   # the reference loop with the same drive: a sampled loop, not the ODE
        from harness.paper import drive_loop
        sol = drive_loop.simulate(case, t)
        qt_c = _qt(case)
        err = float(np.max(np.linalg.norm(qt_c - sol["q_tilde"], axis=1)))
        scale = float(np.max(np.linalg.norm(sol["q_tilde"], axis=1)))
        return {"case": case.name, "beta": case.beta, "reference": "reference loop on the drive (Python)",
                "max_error_deg": math.degrees(err), "max_q_tilde_deg": math.degrees(scale),
                "relative": err / scale if scale > 0 else math.inf, "agrees": err <= MONO_TOL * scale,
                "electrical": []}
    from harness.paper import monolithic
    sol = monolithic.simulate_case(case, t)
    qt_c = _qt(case)
    err = float(np.max(np.linalg.norm(qt_c - sol["q_tilde"], axis=1)))
    scale = float(np.max(np.linalg.norm(sol["q_tilde"], axis=1)))
    return {"case": case.name, "beta": case.beta, "max_error_deg": math.degrees(err),
            "max_q_tilde_deg": math.degrees(scale), "relative": err / scale if scale > 0 else math.inf,
            "agrees": err <= MONO_TOL * scale, "electrical": electrical_rows(case, t, sol)}


def check_monolithic(results, workers: int = 1, rows: list | None = None) -> Check:  # noqa: ANN001
    """rows: the per-case comparisons (_mono_case) if already computed elsewhere."""
    if rows is None and workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            rows = list(ex.map(_mono_case, results.cases))
    elif rows is None:
        rows = [_mono_case(c) for c in results.cases]
    ok = all(r["agrees"] for r in rows)
    detail = f"max |q_tilde_cosim - q_tilde_mono| <= {MONO_TOL:g} max |q_tilde_mono| in every case"
    if any("reference" in r for r in rows):
        detail += ("; on a drive the reference is not the continuous-time closed loop but the same sampled loop "
                   "with the same drive, in Python (harness/paper/drive_loop.py)")
    return Check("monolithic agreement", ok, detail, [{k: v for k, v in r.items() if k != "electrical"} for r in rows])


def check_electrical(mono_rows: list[dict[str, Any]]) -> Check:
    """u_P, I_P against the monolithic solution, window by window (the rows of check_monolithic)."""
    rows = [e for r in mono_rows for e in r.get("electrical", [])]
    if mono_rows and all("reference" in r for r in mono_rows):
        return Check("monolithic agreement, electrical", True, "not applicable on a drive: u_P and I_P are "
                     "judged against the continuous-time loop, which a sampled drive is not (its reference loop "
                     "is compared on q_tilde above)", applicable=False)
    if not rows:
        return Check("monolithic agreement, electrical", True, "not applicable: no recorded row after "
                     f"{ELEC_FROM:g} s", applicable=False)
    ok = all(r["agrees"] for r in rows)
    worst = max(rows, key=lambda r: r["relative"])
    n_alt = sum(r["alternations"] for r in rows if r["from_s"] == ELEC_FROM)
    return Check("monolithic agreement, electrical", ok,
                 f"u_P[i], I_P[i]: max |x_cosim - x_mono| <= {ELEC_TOL:g} max |x_mono| in every decade window "
                 f"from {ELEC_FROM:g} s to T, and no sign alternation of u_P over consecutive rows that the "
                 f"monolithic u_P does not have; worst {100 * worst['relative']:.3g} % ({worst['signal']}, "
                 f"{worst['case']}, [{worst['from_s']:g}, {worst['to_s']:g}] s), {n_alt} alternation(s)", rows)


HYPOTHESES = "Theorem 2 hypotheses (35)-(38)"
GUARANTEED = ("bound (40)", "Remark 2", "Corollary 1")  # what Theorem 2 guarantees when (35)-(39) hold


def check_hypotheses(results) -> Check:  # noqa: ANN001
    rows = theorem2.results_rows(results)
    ok, ok_all = theorem2.verdict(rows)
    return Check(HYPOTHESES, ok, theorem2.describe(rows), theorem2.summary_rows(rows), kind="hypothesis",
                 extra={"holds": ok, "holds_every_reading": ok_all,
                        "default_reading": theorem2.DEFAULT.label(), "rows": rows})


# the checks whose hypotheses are the ideal loop: continuous-time control, exact measurements, no limit
IDEAL_LOOP = GUARANTEED + (HYPOTHESES, "monolithic agreement, electrical")


def drive_departures(results) -> str:  # noqa: ANN001
    """How the runs' drives depart from the ideal loop, each clause once ('' without a drive)."""
    return ", ".join(dict.fromkeys(p for c in results.cases for p in departures(c)))


def on_drive(checks: list[Check], results) -> None:  # noqa: ANN001
    """On a drive the paper's results assume a loop the run does not have: say how it departs."""
    how = drive_departures(results)
    if not how:
        return
    for c in checks:
        if c.name in IDEAL_LOOP and c.applicable:
            c.detail = (f"on a drive ({how}), outside the ideal loop (continuous time, exact measurements, "
                        f"no voltage limit) that this assumes, so the result says how the drive departs from "
                        f"the paper, not whether the law is right: " + c.detail)


def qualify(checks: list[Check], hyp: Check) -> None:
    """Say on the rows of (40), Remark 2 and Corollary 1 whether they are guaranteed or observed."""
    pre = ("guaranteed by Theorem 2 (its hypotheses (35)-(39) hold) and observed: " if hyp.passed else
           "observed on these runs, not guaranteed (Theorem 2's hypotheses fail): ")
    for c in checks:
        if c.name in GUARANTEED and c.applicable:
            c.detail = pre + c.detail


def run_checks(results, workers: int = 1, executor=None, ready=None) -> list[Check]:  # noqa: ANN001
    """Every check; executor: a process pool that solves the monolithic references while this
    process does the rest (else they use `workers` processes of their own); ready: called with
    the bound check as soon as it is computed, before the others (the caller draws its figure
    meanwhile; its detail is qualified later, by the hypotheses)."""
    if not results.cases:
        return [Check("cases", False, "the results hold no case: nothing to check")]
    # the stiffest (largest beta) first: they take the longest
    order = sorted(results.cases, key=lambda c: -c.beta)
    mono_of = {c.name: executor.submit(_mono_case, c) for c in order} if executor is not None else None
    table = bound_table(results)
    bound_check = check_bound(results, table)
    if ready is not None:
        ready(bound_check)
    hyp = check_hypotheses(results)
    if mono_of is not None:
        # this process's own share is done: it solves the references no worker has started yet,
        # the cheapest (submitted last) first, instead of waiting for the workers to reach them
        local = {}
        for c in reversed(order):
            if mono_of[c.name].cancel():
                local[c.name] = _mono_case(c)
        mono_rows = [local[c.name] if c.name in local else mono_of[c.name].result() for c in results.cases]
    elif workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            mono_rows = list(ex.map(_mono_case, results.cases))
    else:
        mono_rows = [_mono_case(c) for c in results.cases]
    out = [
        check_preconditions(results),
        bound_check,
        hyp,
        check_remark2(results),
        check_corollary1(results),
        check_monolithic(results, workers, mono_rows),
        check_electrical(mono_rows),
    ]
    qualify(out, hyp)
    on_drive(out, results)
    return out
