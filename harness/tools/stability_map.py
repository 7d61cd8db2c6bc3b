"""Where the sampled loop holds: ``python -m harness map SCENARIO -o OUT``.

    python -m harness map SCENARIO -o OUT [--periods H ...] [--betas B ...] [--gains gains.json] [--T T]

A grid of sample periods (log-spaced, default 12 from 1 us to 1 ms) against beta (default 6,
log-spaced from 2 to 10), each cell a run of the scenario on its drive (its "drive" table, or an
ideal drive when it has none) with that period and beta, for --T seconds (default min(T, 0.5 s)),
every case of it (the worst counts). A cell's verdict:

    diverged    the run stopped (the divergence guard, a non-finite value)
    saturated   more than half of the samples after 0.1 s at the voltage limit: the loop is out of
                its linear range, unstable and held by the amplifier in a limit cycle, or asking
                for more voltage than the amplifier has
    stable      otherwise; its value is max ||q_tilde|| over the last half of the run [deg]

Over it, per beta, the PREDICTED boundary: the longest period with which the linearised
sampled-data loop (harness/paper/sampled_loop.py) is stable, computed without a run, and h_lim of
the explicit coupling's formula (the current loop alone, harness/coupling/limits.py) for
comparison. OUT/map.svg (the heat map, diverged and saturated cells crossed out, both boundaries
drawn), OUT/map.csv (one row per cell), OUT/map.md.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PERIODS = tuple(float(h) for h in np.geomspace(1e-6, 1e-3, 12))
BETAS = tuple(float(f"{b:.3g}") for b in np.geomspace(2.0, 10.0, 6))
MAX_T = 0.5
SATURATED_UNSTABLE = 0.5
VERDICTS = ("stable", "saturated", "diverged")


@dataclass
class Cell:
    period: float
    beta: float
    verdict: str
    max_q_tilde_late_deg: float
    q_tilde_T_deg: float
    saturated_fraction: float | None
    reason: str = ""


def cell_scenario(data: dict[str, Any], period: float, beta: float, T: float) -> dict[str, Any]:
    """The scenario of one cell (what `harness run` of that cell runs)."""
    return {**data, "name": f"{data.get('name', 'map')}-map", "T": T, "betas": [beta],
            "drive": {**data.get("drive", {}), "sample_period_s": period}}


def run_cell(data: dict[str, Any], base_dir: Path | None, period: float, beta: float, T: float,
             plant_fmu: str, controller_fmu: str) -> Cell:
    from harness.execution import planning
    from harness.execution.case import simulate
    from harness.execution.scenario import from_dict
    from harness.system.errors import DivergenceError, MasterError
    scen = from_dict(cell_scenario(data, period, beta, T), "map", base_dir)
    late, qT, sat = 0.0, 0.0, None
    for plan in planning.make_plans(scen, Path(tempfile.gettempdir()), plant_fmu, controller_fmu, prepared=False):
        try:
            s = simulate(plan, pair=planning.prepare_pair(plan)).summary
        except (DivergenceError, MasterError) as exc:
            return Cell(period, beta, "diverged", math.inf, math.inf, sat, " ".join(str(exc).split())[:200])
        late = max(late, float(s["max_q_tilde_late_deg"]))
        qT = max(qT, float(s["extrema"]["q_tilde_norm_T_deg"]))
        f = s.get("saturated_fraction")
        if f is not None:
            sat = max(sat or 0.0, float(f))
    verdict = "saturated" if sat is not None and sat > SATURATED_UNSTABLE else "stable"
    return Cell(period, beta, verdict, late, qT, sat)


@dataclass
class Boundary:
    beta: float
    predicted: float          # the linearised loop's stability limit [s]
    h_lim: float              # today's formula (current loop, with the delay)
    observed: float | None    # the first grid period that is not stable (None: all stable)


def delay_of(data: dict[str, Any]) -> int:
    jacobi = (data.get("step", {}).get("coupling") or "gauss-seidel") == "jacobi"
    return int(data.get("drive", {}).get("delay_samples", 0)) + int(jacobi)


def predicted_boundaries(data: dict[str, Any], base_dir: Path | None, betas: list[float], plant_fmu: str,
                         controller_fmu: str, model_delay: bool = True) -> list[tuple[float, float, float]]:
    """(beta, predicted limit, h_lim) per beta, without a run (model_delay: the predictor's seam)."""
    from harness.coupling.limits import h_limit_delayed
    from harness.execution.scenario import from_dict
    from harness.paper import sampled_loop as sl
    from harness.tools.design import scenario_inputs
    scen = from_dict({**data, "betas": [betas[0]]}, "map", base_dir)
    inputs = scenario_inputs(scen, plant_fmu, controller_fmu)
    q_f = np.asarray(inputs["trajectory"](inputs["T"])[0], dtype=float)
    delay = delay_of(data)
    P = inputs["plant"]
    L, R = [P["L[1]"], P["L[2]"]], [P["R[1]"], P["R[2]"]]
    out = []
    for b in betas:
        lin = sl.linearise(P, inputs["controller"], b, q_f, np.asarray(data.get("tau_dist", [0.0, 0.0]), dtype=float))
        out.append((b, sl.stability_limit(lin, delay, model_delay=model_delay),
                    h_limit_delayed(L, R, lin.gamma_I, delay)))
    return out


def observed_boundary(cells: list[Cell], beta: float) -> float | None:
    col = sorted((c for c in cells if c.beta == beta), key=lambda c: c.period)
    return next((c.period for c in col if c.verdict != "stable"), None)


def grid_index(periods: list[float], h: float | None) -> int:
    """The index of the first grid period above h (len(periods) when none): the cell in which a
    boundary at h falls."""
    if h is None:
        return len(periods)
    return next((i for i, p in enumerate(sorted(periods)) if p > h), len(periods))


def edges(v: list[float]) -> np.ndarray:
    """Cell edges of log-spaced centres (geometric midpoints, the ends mirrored)."""
    a = np.log10(np.asarray(sorted(v), dtype=float))
    if len(a) == 1:
        return 10.0 ** np.array([a[0] - 0.5, a[0] + 0.5])
    mid = (a[1:] + a[:-1]) / 2
    return 10.0 ** np.r_[2 * a[0] - mid[0], mid, 2 * a[-1] - mid[-1]]


def map_svg(cells: list[Cell], periods: list[float], betas: list[float], bounds: list[Boundary], title: str) -> str:
    from harness.output.svg import Figure, colour_of
    ps, bs = sorted(periods), sorted(betas)
    vals = [c.max_q_tilde_late_deg for c in cells if c.verdict == "stable" and c.max_q_tilde_late_deg > 0]
    lo, hi = (min(vals), max(vals)) if vals else (1e-3, 1.0)
    if hi <= lo:
        lo, hi = lo / 10, hi * 10
    at = {(c.period, c.beta): c for c in cells}
    fills = [[colour_of(at[(p, b)].max_q_tilde_late_deg, lo, hi) if at[(p, b)].verdict == "stable" else "#d9d9d9"
              for p in ps] for b in bs]
    crossed = np.array([[at[(p, b)].verdict != "stable" for p in ps] for b in bs])
    fig = Figure(8.5, 4.2)
    axs = fig.subplots(1, 2, wspace=0.08, right=0.2, bottom=0.65, top=0.55)
    ax, bar = axs[0, 0], axs[0, 1]
    x0, y0, w, h = ax.box
    ax.box = (x0, y0, w * 1.85, h)
    bx0, by0, bw, bh = bar.box
    bar.box = (x0 + w * 1.85 + 0.75 * 96, by0, 0.25 * 96, bh)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.heatmap(edges(ps), edges(bs), fills, crossed)
    order = sorted(bounds, key=lambda q: q.beta)
    ax.plot([q.predicted for q in order], [q.beta for q in order], label="predicted (linearised loop)", lw=2.0,
            colour="#d62728")
    ax.plot([q.h_lim for q in order], [q.beta for q in order], label="h_lim (current loop)", lw=1.5, dashed=True,
            colour="#ff7f0e")
    ax.xlim = (float(edges(ps)[0]), float(edges(ps)[-1]))
    ax.ylim = (float(edges(bs)[0]), float(edges(bs)[-1]))
    ax.xlabel, ax.ylabel = "sample period [s]", "beta"
    ax.legend(8.0)
    ys = np.geomspace(lo, hi, 41)
    bar.set_yscale("log")
    bar.heatmap([0.0, 1.0], edges(list(ys)), [[colour_of(float(v), lo, hi)] for v in ys], gap=0.0)
    bar.ylim = (float(edges(list(ys))[0]), float(edges(list(ys))[-1]))
    bar.xlim = (0.0, 1.0)
    bar.show_xticklabels = False
    bar.title = "deg"
    fig.suptitle(title + "\nmax ||q_tilde|| over the last half of each run; crossed: diverged or saturated")
    return fig.svg()


def map_csv(cells: list[Cell]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["period_s", "beta", "verdict", "max_q_tilde_late_deg", "q_tilde_T_deg", "saturated_fraction", "reason"])
    for c in sorted(cells, key=lambda c: (c.beta, c.period)):
        w.writerow([repr(c.period), repr(c.beta), c.verdict, repr(c.max_q_tilde_late_deg), repr(c.q_tilde_T_deg),
                    "" if c.saturated_fraction is None else repr(c.saturated_fraction), c.reason])
    return buf.getvalue()


def map_md(cells: list[Cell], periods: list[float], betas: list[float], bounds: list[Boundary], name: str,
           T: float, drive: dict[str, Any], wall: float) -> str:
    from harness.output.report import fmt, md_table
    ps = sorted(periods)
    at = {(c.period, c.beta): c for c in cells}
    mark = {"diverged": "div", "saturated": "sat"}
    grid = [{"beta": b, **{f"{p:.3g} s": (mark[at[(p, b)].verdict] if at[(p, b)].verdict in mark
                                          else fmt(at[(p, b)].max_q_tilde_late_deg)) for p in ps}}
            for b in sorted(betas)]
    rows = []
    for q in sorted(bounds, key=lambda q: q.beta):
        ip, io_ = grid_index(ps, q.predicted), grid_index(ps, None if q.observed is None else q.observed * (1 - 1e-12))
        rows.append({"beta": q.beta, "predicted limit [s]": q.predicted, "h_lim [s]": q.h_lim,
                     "predicted / h_lim": q.predicted / q.h_lim if math.isfinite(q.h_lim) else math.nan,
                     "first unstable cell [s]": q.observed if q.observed is not None else "none on the grid",
                     "cells between": abs(ip - io_)})
    return "\n".join([
        f"# Where the sampled loop holds: `{name}`", "",
        f"Each cell: the scenario with that sample period and beta for {T:g} s on its drive "
        f"(`{json.dumps({k: v for k, v in drive.items() if k != 'sample_period_s'})}`), every case; "
        "max ||q_tilde|| over the last half of the run [deg], `div` a diverged run, `sat` one with more than "
        f"{SATURATED_UNSTABLE:.0%} of the samples after 0.1 s at the voltage limit (unstable and held by the "
        f"amplifier, or asking for more than it gives). {len(cells)} runs in {wall:.1f} s.",
        "", md_table(grid), "",
        "The boundary per beta: predicted from the linearised sampled-data loop (spectral radius 1, no run), "
        "h_lim of the explicit coupling's formula (the current loop alone), and the first period of the grid "
        "that is not stable (\"cells between\": how many grid cells the prediction is from it).", "",
        md_table(rows), "", "![map](map.svg)", ""])


def add_parser(sub: Any, debug_default: Any) -> None:
    """The ``map`` subcommand (called by harness/cli.py)."""
    from harness.system import paths
    sp = sub.add_parser("map", help="the sampled loop over sample periods x beta, with the predicted stability "
                                    "boundary (harness/tools/stability_map.py)",
                        description=__doc__.split("\n\n")[0] + " See harness/tools/stability_map.py.")
    sp.add_argument("scenario", help="scenario file (its drive: sample period replaced per cell)")
    sp.add_argument("-o", "--out", metavar="OUT", required=True, help="folder of map.svg, map.csv, map.md")
    sp.add_argument("--periods", type=float, nargs="+", metavar="H",
                    help="sample periods [s] (default: 12 log-spaced from 1e-6 to 1e-3)")
    sp.add_argument("--betas", type=float, nargs="+", metavar="B",
                    help="betas (default: " + ", ".join(f"{b:g}" for b in BETAS) + ")")
    sp.add_argument("--gains", metavar="GAINS.json", help="a controller table (design -o) over the scenario's")
    sp.add_argument("--T", type=float, help=f"each run's horizon [s] (default: min(T, {MAX_T:g}))")
    paths.add_fmu_arguments(sp)
    sp.add_argument("--debug", action="store_true", default=debug_default, help=argparse.SUPPRESS)


def load_gains(path: str | Path) -> dict[str, float]:
    """A design's gains file: a JSON object of controller parameter -> number."""
    from harness.system.errors import InputError
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"--gains {path}: not a gains file ({exc})") from None
    if not isinstance(d, dict) or not all(isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
                                          and math.isfinite(v) for k, v in d.items()):
        raise InputError(f"--gains {path}: expected a JSON object of controller parameter -> finite number")
    return {k: float(v) for k, v in d.items()}


def cli_main(args: Any) -> int:
    from harness.execution.scenario import load_scenario
    from harness.output.results import atomic_write_text
    from harness.system.errors import InputError
    from harness.system.pair import check_fmus
    check_fmus(args.plant, args.controller)
    scen = load_scenario(Path(args.scenario))
    data = scen.to_dict()
    if args.gains:
        data["controller"] = {**data["controller"], **load_gains(args.gains)}
    periods = sorted(args.periods) if args.periods else list(PERIODS)
    betas = sorted(args.betas) if args.betas else list(BETAS)
    for name, vals in (("--periods", periods), ("--betas", betas)):
        if not all(math.isfinite(v) and v > 0 for v in vals) or len(set(vals)) != len(vals):
            raise InputError(f"{name}: expected distinct numbers > 0")
    T = float(args.T) if args.T is not None else min(float(data["T"]), MAX_T)
    if not (math.isfinite(T) and T > 0):
        raise InputError(f"--T: expected a number > 0, got {args.T!r}")
    t0 = time.perf_counter()
    preds = predicted_boundaries(data, scen.base_dir, betas, str(args.plant), str(args.controller))
    cells = [run_cell(data, scen.base_dir, p, b, T, str(args.plant), str(args.controller)) for b in betas for p in periods]
    wall = time.perf_counter() - t0
    bounds = [Boundary(b, hp, hl, observed_boundary(cells, b)) for b, hp, hl in preds]
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    title = f"{scen.name}: {len(periods)} periods x {len(betas)} betas, {T:g} s each"
    atomic_write_text(out / "map.svg", map_svg(cells, periods, betas, bounds, title))
    atomic_write_text(out / "map.csv", map_csv(cells))
    atomic_write_text(out / "map.md", map_md(cells, periods, betas, bounds, scen.name, T, data.get("drive", {}), wall))
    n = {v: sum(1 for c in cells if c.verdict == v) for v in VERDICTS}
    print(f"map of {scen.name}: {len(cells)} cells ({n['stable']} stable, {n['saturated']} saturated, "
          f"{n['diverged']} diverged) in {wall:.1f} s -> {out / 'map.md'}")
    for q in bounds:
        print(f"  beta = {q.beta:<6g} predicted limit {q.predicted:.4g} s, h_lim {q.h_lim:.4g} s, first unstable "
              f"cell {'none' if q.observed is None else format(q.observed, '.3g') + ' s'}")
    return 0
