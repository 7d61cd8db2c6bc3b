"""Gains for a scenario's drive: ``python -m harness design SCENARIO --for drive``.

The design space: beta and one scale factor per gain group of (29), gamma_I1..5, gamma_s1..4 and
gamma_e1..5 (the scenario's values times the scale). A candidate is admissible when

  1. the drive's period is at most half of the sampled loop's stability limit with the drive's
     delay (harness/paper/sampled_loop.py: the spectral radius of the linearised loop),
  2. one encoder count moves u_P by at most u_max / 10 (the direct feedthrough d u_P / d q),
  3. a run of the scenario on its drive (the harness's own sampled loop, every case) does not
     diverge and saturates at most 1 % of the samples after 0.1 s in every case;

1 and 2 cost no run and are checked first. The objective is the largest, over the cases, of
max ||q_tilde|| over the last half of T. The search is a grid (the scales in decades from 1
down to 1e-3, beta on a grid from 2) and then a pattern search in log space from its best point,
the steps halved down to a factor 10^(1/32); every choice is a fixed order, so a scenario
always gives the same design. Every run is recorded: the front of the runs (tracking against
saturated fraction and encoder kick) goes into the design report.
"""
from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

GROUPS = {"I": tuple(f"gamma_I{i}" for i in range(1, 6)), "s": tuple(f"gamma_s{i}" for i in range(1, 5)),
          "e": tuple(f"gamma_e{i}" for i in range(1, 6))}
GRID_SCALES = (1.0, 0.1, 0.01, 0.001)   # each group's scale on the grid: decades
GRID_BETAS = (2.0, 3.0, 4.0, 6.0, 10.0)
MARGIN = 0.5            # the period at most this fraction of the loop's stability limit
MAX_SATURATED = 0.01    # saturated samples after 0.1 s
KICK_FRACTION = 0.1     # one encoder count moves u_P by at most this fraction of u_max
MAX_RUNS = 1000         # runs of the whole search (each case of a candidate counts once)
LATTICE = 32            # the pattern search's finest step: 10^(1/LATTICE)
DEG = math.pi / 180.0


@dataclass
class Candidate:
    beta: float
    scales: dict[str, float]                 # "I", "s", "e"
    limit: float = math.nan                  # the loop's stability limit [s] (with the delay)
    kick: float = math.nan                   # V per encoder count
    reason: str = ""                         # why rejected ("" = admissible)
    ran: bool = False
    objective: float = math.inf              # max over cases of max ||q_tilde|| late [deg]
    saturated: float = math.nan              # max over cases
    q_tilde_T: float = math.nan              # max over cases [deg]
    per_case: list[dict[str, Any]] = field(default_factory=list)

    @property
    def key(self) -> tuple[float, ...]:
        return (self.beta,) + tuple(self.scales[g] for g in GROUPS)

    @property
    def admissible(self) -> bool:
        return not self.reason and self.ran


def scaled_gains(controller: dict[str, float], scales: dict[str, float]) -> dict[str, float]:
    return {n: scales[g] * float(controller[n]) for g, names in GROUPS.items() for n in names}


@dataclass
class Problem:
    """What a candidate is judged against: the scenario, its drive, the FMUs."""

    scenario: dict[str, Any]        # scen.to_dict()
    base_dir: Path | None
    plant: dict[str, float]          # FMU defaults with the scenario's overrides
    controller: dict[str, float]
    q_f: np.ndarray
    plant_fmu: str
    controller_fmu: str
    margin: float = MARGIN
    max_saturated: float = MAX_SATURATED
    kick_fraction: float = KICK_FRACTION
    runs: int = 0

    @property
    def drive(self) -> dict[str, Any]:
        return self.scenario.get("drive", {})

    @property
    def period(self) -> float:
        return float(self.drive["sample_period_s"])

    @property
    def delay(self) -> int:
        jacobi = (self.scenario.get("step", {}).get("coupling") or "gauss-seidel") == "jacobi"
        return int(self.drive.get("delay_samples", 0)) + int(jacobi)

    @property
    def tau(self) -> np.ndarray:
        return np.asarray(self.scenario.get("tau_dist", [0.0, 0.0]), dtype=float)

    @property
    def u_max(self) -> float:
        return float(self.drive.get("u_max_V", 0.0))

    def gains(self, cand: Candidate) -> dict[str, float]:
        return scaled_gains(self.controller, cand.scales)


def judge_cheap(prob: Problem, cand: Candidate) -> None:
    """Constraints 1 and 2 (no run): cand.limit, cand.kick and cand.reason."""
    from harness.paper import sampled_loop as sl
    lin = sl.linearise(prob.plant, {**prob.controller, **prob.gains(cand)}, cand.beta, prob.q_f, prob.tau)
    cand.kick = sl.encoder_kick(lin, int(prob.drive.get("encoder_bits", 0)))
    if prob.u_max > 0 and cand.kick > prob.kick_fraction * prob.u_max:
        cand.reason = f"encoder kick {cand.kick:.3g} V > {prob.kick_fraction:g} u_max"
        return
    # only stability up to period / margin matters: the scan stops there
    cand.limit = sl.stability_limit(lin, prob.delay, h_max=prob.period / prob.margin, points=48)
    if prob.period > prob.margin * cand.limit:
        cand.reason = f"period {prob.period:.3g} s > {prob.margin:g} x the loop's limit {cand.limit:.3g} s"


def run_candidate(prob: Problem, cand: Candidate) -> None:
    """Constraint 3 and the objective: the scenario at cand's beta and gains, every case."""
    from harness.execution import planning
    from harness.execution.case import simulate
    from harness.execution.scenario import from_dict
    from harness.system.errors import DivergenceError, MasterError
    d = {**prob.scenario, "betas": [cand.beta], "controller": {**prob.scenario.get("controller", {}), **prob.gains(cand)}}
    scen = from_dict(d, "design", prob.base_dir)
    cand.ran = True
    worst, sat, qT = 0.0, 0.0, 0.0
    for plan in planning.make_plans(scen, Path(tempfile.gettempdir()), prob.plant_fmu, prob.controller_fmu,
                                    prepared=False):
        prob.runs += 1
        try:
            s = simulate(plan, pair=planning.prepare_pair(plan)).summary
        except (DivergenceError, MasterError) as exc:
            cand.reason = f"{plan.group}: {' '.join(str(exc).split())[:120]}"
            cand.objective = math.inf
            return
        late = float(s.get("max_q_tilde_late_deg", s["extrema"]["max_q_tilde_norm_deg"]))
        f = s.get("saturated_fraction")
        f = 0.0 if f is None else float(f)
        q_T = float(s["extrema"]["q_tilde_norm_T_deg"])
        cand.per_case.append({"case": plan.group, "max_q_tilde_late_deg": late, "q_tilde_T_deg": q_T,
                              "saturated_fraction": f, "u_P_rms_V": s.get("u_P_rms_V")})
        worst, sat, qT = max(worst, late), max(sat, f), max(qT, q_T)
    cand.objective, cand.saturated, cand.q_tilde_T = worst, sat, qT
    if sat > prob.max_saturated:
        cand.reason = f"saturated fraction {sat:.3g} > {prob.max_saturated:g}"


@dataclass
class Search:
    best: Candidate | None
    seen: list[Candidate]
    runs: int
    wall_s: float
    max_runs: int = MAX_RUNS

    @property
    def exhausted(self) -> bool:
        """The run budget ended the search (some candidates were judged without a run)."""
        return self.runs >= self.max_runs


def search(prob: Problem, betas: tuple[float, ...] = GRID_BETAS, scales: tuple[float, ...] = GRID_SCALES,
           max_runs: int = MAX_RUNS, progress: Callable[[str], None] | None = None) -> Search:
    """The grid, then the pattern search from its best admissible point."""
    t0 = time.perf_counter()
    seen: dict[tuple[float, ...], Candidate] = {}

    def evaluate(beta: float, sc: dict[str, float]) -> Candidate:
        cand = Candidate(rounded(beta), {g: rounded(v) for g, v in sc.items()})
        if cand.key in seen:
            return seen[cand.key]
        seen[cand.key] = cand
        judge_cheap(prob, cand)
        if not cand.reason and prob.runs < max_runs:
            run_candidate(prob, cand)
        return cand

    def better(a: Candidate, b: Candidate | None) -> bool:
        return a.admissible and (b is None or a.objective < b.objective)

    # a point: per dimension its grid value and an offset in 1/32 decades (values from the lattice,
    # never multiplied step by step, so a step and its inverse return to the same point)
    best: Candidate | None = None
    where: dict[tuple[float, ...], tuple[tuple[float, int], ...]] = {}
    for beta in betas:
        for sI in scales:
            for ss in scales:
                for se in scales:
                    c = evaluate(beta, {"I": sI, "s": ss, "e": se})
                    where.setdefault(c.key, ((beta, 0), (sI, 0), (ss, 0), (se, 0)))
                    if better(c, best):
                        best = c
    if progress:
        progress(f"grid: {len(seen)} candidates, {prob.runs} runs" +
                 (f", best {best.objective:.4g} deg" if best else ", none admissible"))
    step = LATTICE // 2
    while best is not None and step >= 1 and prob.runs < max_runs:
        moved = False
        at = where[best.key]
        for dim in range(4):
            for sign in (1, -1):
                pt = list(at)
                base, k = pt[dim]
                pt[dim] = (base, k + sign * step)
                vals = [b0 * 10.0 ** (kk / LATTICE) for b0, kk in pt]
                if vals[0] < min(betas) or any(v > 1.0 for v in vals[1:]):
                    continue
                c = evaluate(vals[0], dict(zip(GROUPS, vals[1:])))
                where.setdefault(c.key, tuple(pt))
                if better(c, best):
                    best, moved = c, True
        if not moved:
            step //= 2
    return Search(best, list(seen.values()), prob.runs, time.perf_counter() - t0, max_runs)


def front(cands: list[Candidate]) -> list[Candidate]:
    """The runs no other run beats in all of: objective, saturated fraction, encoder kick."""
    ran = [c for c in cands if c.ran and math.isfinite(c.objective)]

    def dominates(a: Candidate, b: Candidate) -> bool:
        ka, kb = (a.objective, a.saturated, a.kick), (b.objective, b.saturated, b.kick)
        return all(x <= y for x, y in zip(ka, kb)) and ka != kb
    return sorted((c for c in ran if not any(dominates(o, c) for o in ran)), key=lambda c: c.objective)


def rounded(x: float, digits: int = 4) -> float:
    """x to `digits` significant digits: a designed value is written as it was run."""
    return float(f"{x:.{digits - 1}e}")


# ------------------------------------------------------------------------------------ report

def front_figure(cands: list[Candidate], best: Candidate, prob: Problem) -> str:
    """Two panels: tracking against the encoder kick, and against the saturated fraction."""
    from harness.output.svg import Figure
    ran = [c for c in cands if c.ran and math.isfinite(c.objective)]
    fr = front(cands)
    fig = Figure(9.0, 3.8)
    axs = fig.subplots(1, 2, wspace=0.3, bottom=0.65, top=0.5)
    groups = [("admissible", [c for c in ran if c.admissible]),
              ("too saturated", [c for c in ran if not c.admissible]),
              ("front", fr), ("chosen", [best])]
    for ax, xkey, xlabel in ((axs[0, 0], "kick", "u_P per encoder count [V]"),
                             (axs[0, 1], "saturated", "saturated samples after 0.1 s [%]")):
        for label, cs in groups:
            if not cs:
                continue
            x = np.array([getattr(c, xkey) for c in cs], dtype=float) * (100.0 if xkey == "saturated" else 1.0)
            y = np.array([c.objective for c in cs], dtype=float)
            ax.scatter(x, y, label=label, size_px=4.0 if label in ("front", "chosen") else 2.5)
        if xkey == "kick":
            ax.set_xscale("log")
            if prob.u_max > 0:
                lim = prob.kick_fraction * prob.u_max
                ax.plot([lim, lim], [min(c.objective for c in ran), max(c.objective for c in ran)],
                        label=f"{prob.kick_fraction:g} u_max", dashed=True, colour="#444444")
        else:
            ax.plot([100 * prob.max_saturated] * 2, [min(c.objective for c in ran), max(c.objective for c in ran)],
                    label=f"{100 * prob.max_saturated:g} %", dashed=True, colour="#444444")
        ax.set_yscale("log")
        ax.xlabel, ax.ylabel = xlabel, "max ||q_tilde|| late [deg]"
        ax.legend(8.0)
    fig.suptitle(f"{len(ran)} runs of the search: tracking against the encoder kick and the saturation")
    return fig.svg()


def loop_limit(prob: Problem, cand: Candidate) -> float:
    """The sampled loop's stability limit of a candidate, without the scan's cap at period / margin."""
    from harness.paper import sampled_loop as sl
    lin = sl.linearise(prob.plant, {**prob.controller, **prob.gains(cand)}, cand.beta, prob.q_f, prob.tau)
    return sl.stability_limit(lin, prob.delay)


def design_md(prob: Problem, res: Search, gains: dict[str, float], thm_rows: list[dict[str, Any]],
              scenario_name: str) -> str:
    from harness.output.report import md_table
    from harness.paper import theorem2
    b = res.best
    assert b is not None
    limit = loop_limit(prob, b)
    rejected: dict[str, int] = {}
    for c in res.seen:
        if c.reason:
            kind = ("encoder kick" if c.reason.startswith("encoder") else "stability margin"
                    if c.reason.startswith("period") else "saturation" if c.reason.startswith("saturated")
                    else "diverged")
            rejected[kind] = rejected.get(kind, 0) + 1
    d = prob.drive
    gain_rows = [{"gain": n, "given": float(prob.controller[n]), "designed": gains[n],
                  "scale": b.scales[g]} for g, names in GROUPS.items() for n in names]
    fr = front(res.seen)
    front_rows = [{"beta": c.beta, "scale gamma_I": c.scales["I"], "scale gamma_s": c.scales["s"],
                   "scale gamma_e": c.scales["e"], "max ||q_tilde|| late [deg]": c.objective,
                   "||q_tilde(T)|| [deg]": c.q_tilde_T, "saturated [%]": 100 * c.saturated,
                   "kick [V/count]": c.kick,
                   "admissible": c.admissible, "chosen": "yes" if c is b else ""} for c in fr[:20]]
    ok_d, ok_all = theorem2.verdict(thm_rows)
    failing = sorted({r["gain"] for r in thm_rows if r["default"] and not r["holds"]})
    if ok_all:
        guarantee = "Theorem 2's hypotheses (35)-(38) hold for these gains under every reading: the guarantee is kept."
    else:
        some = sorted({r["gain"] for r in thm_rows if not r["holds"]})
        where = (f"under the default reading for {', '.join(failing)}" if not ok_d else
                 f"under some reading of the text (not the default one) for {', '.join(some)}")
        guarantee = (f"**These gains give up Theorem 2's guarantee.** Its hypotheses fail {where}: the bound (40), "
                     "Remark 2 and Corollary 1 are no longer proved for this loop; what it tracks is what the runs "
                     "above show, on this drive, for these cases.")
    lines = [
        f"# Gains for the drive of `{scenario_name}`", "",
        f"The drive: a sample period of {prob.period:g} s, "
        f"{'a one-sample computation delay' if int(d.get('delay_samples', 0)) else 'no computation delay'}, "
        f"{'a ' + format(prob.u_max, 'g') + ' V amplifier' if prob.u_max > 0 else 'no voltage limit'}, "
        f"{str(int(d['encoder_bits'])) + '-bit encoder' if d.get('encoder_bits') else 'an ideal angle'}, "
        f"{format(float(d.get('current_noise_A', 0.0)), 'g')} A current noise.", "",
        "## The design", "",
        f"beta = {b.beta:g}; gamma_I1..5 x {b.scales['I']:g}, gamma_s1..4 x {b.scales['s']:g}, "
        f"gamma_e1..5 x {b.scales['e']:g} (the scenario's values times the scale). "
        f"`python -m harness run` of the scenario with these gains and `\"betas\": [{b.beta:g}]` "
        f"(`designed.json` here):", "",
        md_table(b.per_case), "",
        "The constraints, each with its value for the chosen design:", "",
        md_table([
            {"constraint": f"period <= {prob.margin:g} x the sampled loop's stability limit (with the delay)",
             "value": f"{prob.period:.4g} s = {prob.period / limit:.3g} x {limit:.4g} s", "holds": True},
            {"constraint": f"<= {100 * prob.max_saturated:g} % samples saturated after 0.1 s (every case)",
             "value": f"{100 * b.saturated:.3g} %", "holds": b.saturated <= prob.max_saturated},
            {"constraint": f"one encoder count moves u_P by <= {prob.kick_fraction:g} u_max",
             "value": f"{b.kick:.4g} V" + (f" (limit {prob.kick_fraction * prob.u_max:.4g} V)" if prob.u_max > 0
                                          else " (no voltage limit: not constrained)"),
             "holds": prob.u_max <= 0 or b.kick <= prob.kick_fraction * prob.u_max}]), "",
        "The gains (a scenario's `controller` table):", "", md_table(gain_rows), "",
        "## The search", "",
        f"{len(res.seen)} candidates, {res.runs} runs (each case of each candidate run once) in "
        f"{res.wall_s:.1f} s; rejected: " + (", ".join(f"{n} by {k}" for k, n in sorted(rejected.items())) or "none")
        + ". The grid: beta in " + ", ".join(f"{x:g}" for x in GRID_BETAS) + ", each scale in "
        + ", ".join(f"{x:g}" for x in GRID_SCALES) + "; then a pattern search in log space from the grid's best, "
        "down to steps of 10^(1/32)." + (f" **The budget of {res.max_runs} runs ended the search** (--max-runs): "
                                        "a larger one may find better gains." if res.exhausted else ""), "",
        "The front (no other run is better in all of tracking, saturation and encoder kick; "
        "at most 20 rows):", "", md_table(front_rows), "",
        "![front](design_front.svg)", "",
        "## Theorem 2's hypotheses for these gains", "",
        guarantee, "",
        md_table(theorem2.summary_rows(thm_rows)), ""]
    return "\n".join(lines)
