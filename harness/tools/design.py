"""Gains that satisfy Theorem 2's hypotheses (35)-(38) for a scenario: ``python -m harness design``.

    python -m harness design [scenario] -o gains.json [--for theorem2|drive] [--margin 0.1] [--run OUT [--baseline DIR]]

For the scenario's true plant, its controller's nominal model and its reference (harness.paper.theorem2),
every requirement is taken under every reading of the text and every initial error, and the
largest kept: a guarantee must not depend on how a misprint is read. Each gain is then the
scenario's own value where that already satisfies it, else the requirement times (1 + margin).
gamma_0 also keeps (39) for the scenario's betas (beta > sqrt(5 / gamma_0)); beta >= 2 is not a
gain. The output is a JSON object {controller parameter: value}, a scenario's "controller" table
as it is.

With --for drive: instead, gains for the scenario's drive (its "drive" table), found by runs of
its sampled loop over beta and the scales of the gamma_I, gamma_s and gamma_e groups
(harness/tools/drive_design.py): the period at most half of the loop's stability limit with the
delay, at most 1 % saturated samples after 0.1 s, one encoder count moving u_P by at most
u_max / 10; the smallest max ||q_tilde|| over the last half of T over the cases. The gains file
is the controller table; the report (design.md, design_front.svg: the search's front, and
Theorem 2's rows for the gains, which such gains may fail) and designed.json (the scenario at
the designed beta) go to --report, else the --run folder, else the gains file's folder.

With --run OUT: the scenario with those gains into OUT/designed (checks with
--require-guarantee, not with --for drive), the scenario as given into OUT/given (or --baseline: an existing results
folder of it), and OUT/comparison.md comparing the two designs (also appended to the designed
run's report.md). The exit status is the designed run's.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from harness import coupling

from harness.tools.drive_design import MAX_RUNS as MAX_DRIVE_RUNS

TARGETS = ("theorem2", "drive")

MARGIN = 0.1
DEG = math.pi / 180.0


def fmu_start_values(path: str | Path) -> dict[str, float]:
    """The Real (FMI 3.0: Float64) parameters' start values of an FMU (its defaults)."""
    from fmpy import read_model_description
    from harness.system.fmu import REAL_TYPES
    md = read_model_description(str(path))
    return {v.name: float(v.start) for v in md.modelVariables
            if v.causality == "parameter" and v.type in REAL_TYPES and v.start is not None}


def scenario_inputs(scen: Any, plant_fmu: str | Path, controller_fmu: str | Path) -> dict[str, Any]:
    """What the design needs from a scenario: plant and controller parameters (FMU defaults with
    the scenario's overrides), the reference, T, betas, initial errors (name, q_tilde(0), q_d_dot(0))."""
    from harness.system import trajectory
    d = scen.data
    traj = trajectory.from_spec(d["trajectory"], scen.base_dir)
    q_d0, q_d_dot0 = (np.asarray(v, dtype=float) for v in traj(0.0))
    errors = []
    for c in d["cases"]:
        qt0 = (np.asarray(c["q_tilde0_deg"], dtype=float) * DEG if "q_tilde0_deg" in c
               else np.asarray(c["q0_deg"], dtype=float) * DEG - q_d0)
        errors.append((c["name"], qt0, q_d_dot0))
    return {"plant": {**fmu_start_values(plant_fmu), **d["plant"]},
            "controller": {**fmu_start_values(controller_fmu), **d["controller"]},
            "trajectory": traj, "T": float(d["T"]), "betas": [float(b) for b in d["betas"]], "errors": errors}


def design_gains(inputs: dict[str, Any], margin: float = MARGIN) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """(gains, the rows of the given design): each gain kept where it satisfies its largest
    requirement over every reading and initial error, else that requirement x (1 + margin)."""
    from harness.paper import theorem2  # CasADi: not at the parser's import
    consts = theorem2.all_constants(inputs["plant"], inputs["controller"], inputs["trajectory"], inputs["T"])
    rows = theorem2.hypothesis_rows(consts, inputs["controller"], inputs["errors"])
    need = theorem2.required_max(rows)
    need["gamma_0"] = max(need.get("gamma_0", 0.0), 5.0 / min(inputs["betas"]) ** 2)  # (39), strict
    gains = {}
    for g in theorem2.GAINS:
        given = theorem2.gain_value(inputs["controller"], g)
        strict = g == "gamma_0" and given <= 5.0 / min(inputs["betas"]) ** 2
        gains[g] = given if given >= need[g] and not strict else (1 + margin) * need[g]
    return gains, rows


SCALED_GAINS = tuple(f"gamma_s{i}" for i in range(1, 5)) + tuple(f"gamma_e{i}" for i in range(1, 6)) + \
    tuple(f"gamma_I{i}" for i in range(1, 6))


def h_lim_hat(controller: dict[str, float], beta: float, delay: int, scale: float = 1.0) -> float:
    """The controller FMU's h_lim_hat for these parameters, the gains of SCALED_GAINS x scale."""
    from harness.coupling.limits import h_limit
    from harness.paper.oya_reference import GE_NAMES, GI_NAMES, GS_NAMES, gains_29
    c = controller
    L = [c["L_hat[1]"], c["L_hat[2]"]]
    rho_l = c.get("rho_l", 0.0) or max(L)
    _, _, g_I = gains_29(beta, c["gamma_0"], [scale * c[n] for n in GS_NAMES], [scale * c[n] for n in GE_NAMES],
                         [scale * c[n] for n in GI_NAMES], rho_l)
    h = h_limit(L, [c["R_hat[1]"], c["R_hat[2]"]], g_I)
    return h / 2 if delay else h


def check_design(inputs: dict[str, Any], gains: dict[str, float]) -> list[dict[str, Any]]:
    """The rows of (35)-(38) with the designed gains (every one must hold)."""
    from harness.paper import theorem2  # CasADi: not at the parser's import
    controller = {**inputs["controller"], **gains}
    consts = theorem2.all_constants(inputs["plant"], controller, inputs["trajectory"], inputs["T"])
    return theorem2.hypothesis_rows(consts, controller, inputs["errors"])


# ------------------------------------------------------------------------------ comparison

def _by_beta(results: Any) -> dict[float, Any]:
    out: dict[float, Any] = {}
    for c in sorted(results.cases, key=lambda c: c.beta):
        out.setdefault(c.beta, c)
    return out


def comparison_md(given: Any, designed: Any, gains: dict[str, float], margin: float) -> str:
    """The two designs side by side: gains, gamma_s, gamma_e, gamma_I and h_lim per beta,
    max ||q_tilde|| and peak |u_P| per case."""
    from harness.paper import theorem2  # CasADi: not at the parser's import
    from harness.output.report import fmt, md_table
    cg, cd = given.cases[0].controller_parameters, designed.cases[0].controller_parameters
    g_rows = [{"gain": g, "given": theorem2.gain_value(cg, g), "designed": theorem2.gain_value(cd, g),
               "changed": "yes" if theorem2.gain_value(cg, g) != theorem2.gain_value(cd, g) else ""} for g in gains]
    b_rows = []
    bg, bd = _by_beta(given), _by_beta(designed)
    for beta in sorted(set(bg) & set(bd)):
        row: dict[str, Any] = {"beta": beta}
        for k in ("gamma_s", "gamma_e", "gamma_I"):
            row[f"{k} given"] = bg[beta].controller_parameters.get(k)
            row[f"{k} designed"] = bd[beta].controller_parameters.get(k)
        row["h_lim given [us]"], row["h_lim designed [us]"] = bg[beta].h_lim * 1e6, bd[beta].h_lim * 1e6
        b_rows.append(row)
    names = {c.name: c for c in given.cases}
    groups: dict[str, Any] = {}
    for c in given.cases:
        groups.setdefault(c.group, c)
    c_rows = []
    for c in designed.cases:   # the same case, else the same initial error (a design may change beta)
        o = names.get(c.name) or groups.get(c.group)
        if o is None:
            continue
        c_rows.append({"case": c.name, "max ||q_tilde|| given [deg]": o.extrema["max_q_tilde_norm"] / DEG,
                       "max ||q_tilde|| designed [deg]": c.extrema["max_q_tilde_norm"] / DEG,
                       "peak |u_P| given [V]": o.extrema["peak_abs_u_P"],
                       "peak |u_P| designed [V]": c.extrema["peak_abs_u_P"],
                       "steps given": o.n_steps, "steps designed": c.n_steps})
    return "\n".join([
        "## The two designs compared", "",
        f"Given: `{given.path}`; designed (`python -m harness design`, margin {fmt(margin)}): `{designed.path}`.",
        "", md_table(g_rows), "", "Gains (29) and the step limit per beta:", "", md_table(b_rows), "",
        "Per case (extrema over every step):", "", md_table(c_rows), ""])


# ------------------------------------------------------------------------------------- CLI

def add_parser(sub: Any, debug_default: Any) -> None:
    """The ``design`` subcommand (called by harness/cli.py)."""
    from harness.system import paths
    sp = sub.add_parser("design", help="gains that satisfy Theorem 2's hypotheses (35)-(38), or with --for drive gains "
                                          "for the scenario's drive (harness/tools/design.py)",
                        description=" ".join(__doc__.split("\n\n")[i] for i in (0, 2)).replace(
                            ": ``python -m harness design``.", ".") + " See harness/tools/design.py.")
    sp.add_argument("scenario", nargs="?", help="scenario file (default: the paper's)")
    sp.add_argument("-o", "--out", metavar="GAINS.json", required=True, help="the gains to write")
    sp.add_argument("--margin", type=float, default=MARGIN,
                    help=f"a gain that must change becomes its requirement x (1 + margin) (default {MARGIN})")
    sp.add_argument("--for", dest="target", choices=TARGETS, default="theorem2",
                    help="theorem2 (the default): the smallest gains that satisfy (35)-(38); drive: gains for the "
                         "scenario's drive, found by runs of its sampled loop (harness/tools/drive_design.py; "
                         "they may give up Theorem 2's guarantee, OUT/design.md says which rows fail)")
    sp.add_argument("--max-runs", type=int, default=MAX_DRIVE_RUNS, metavar="N",
                    help=f"with --for drive: at most N runs of the search (default {MAX_DRIVE_RUNS})")
    sp.add_argument("--report", metavar="DIR",
                    help="with --for drive: the folder of design.md, design_front.svg and designed.json "
                         "(default: the --run folder, else the gains file's folder)")
    sp.add_argument("--run", metavar="OUT", help="then run the scenario with these gains and as given, and compare")
    sp.add_argument("--baseline", metavar="DIR", help="with --run: an existing results folder of the given design")
    sp.add_argument("--junit", metavar="FILE",
                    help="with --run: both runs' cases and checks as JUnit XML (one testsuite per run)")
    sp.add_argument("--coupling", choices=coupling.NAMES, help="with --run: coupling scheme")
    sp.add_argument("-j", "--jobs", metavar="N", help="with --run: worker processes")
    paths.add_fmu_arguments(sp)
    sp.add_argument("--debug", action="store_true", default=debug_default, help=argparse.SUPPRESS)


def _run(scenario: dict[str, Any], path: Path, out: Path, args: Any, require: bool,
         harness_main: Callable[[list[str]], int]) -> int:
    path.write_text(json.dumps(scenario, indent=1) + "\n")
    argv = ["run", str(path), "-o", str(out), "--no-progress", "--plant", args.plant, "--controller", args.controller]
    argv += ["--coupling", args.coupling] if args.coupling else []
    argv += ["-j", str(args.jobs)] if args.jobs else []
    argv += ["--require-guarantee"] if require else []
    return harness_main(argv)


def cli_main(args: Any, harness_main: Callable[[list[str]], int]) -> int:
    """The design command; harness_main runs a harness command line (the CLI's main, for --run)."""
    from harness.paper import theorem2  # CasADi: not at the parser's import
    from harness.system.errors import InputError
    from harness.system.pair import check_fmus
    from harness.output.results import atomic_write_text, read_results
    from harness.execution.scenario import PAPER_SCENARIO, load_scenario
    if not (math.isfinite(args.margin) and args.margin >= 0):
        raise InputError(f"--margin: expected a number >= 0, got {args.margin!r}")
    check_fmus(args.plant, args.controller)
    scen = load_scenario(Path(args.scenario) if args.scenario else PAPER_SCENARIO)
    inputs = scenario_inputs(scen, args.plant, args.controller)
    if args.target == "drive":
        return drive_main(args, scen, inputs, harness_main)
    gains, given_rows = design_gains(inputs, args.margin)
    rows = check_design(inputs, gains)
    bad = [r for r in rows if not r["holds"]]
    if bad:  # a bug, not the user's input
        raise RuntimeError(f"the designed gains fail {len(bad)} row(s), e.g. {bad[0]}")
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    atomic_write_text(out, json.dumps(gains, indent=1) + "\n")
    ok_d, ok_all = theorem2.verdict(given_rows)
    print(f"scenario {scen.name}: its gains {'satisfy' if ok_all else 'do not satisfy'} (35)-(38) under every "
          f"reading ({'and' if ok_d else 'nor'} under the default one)")
    for g, v in gains.items():
        was = theorem2.gain_value(inputs["controller"], g)
        print(f"  {g:<9} {v:12.6g}" + ("" if v == was else f"   (was {was:.6g})"))
    print(f"{out}: the gains (a scenario's \"controller\" table); all {len(rows)} rows of (35)-(38) hold under "
          f"every reading")
    if not args.run:
        return 0
    run_dir = Path(args.run)
    run_dir.mkdir(parents=True, exist_ok=True)
    data = scen.to_dict()
    designed = {**data, "name": f"{data['name']}-designed", "controller": {**data["controller"], **gains}}
    rc = _run(designed, run_dir / "designed.json", run_dir / "designed", args, True, harness_main)
    base = Path(args.baseline) if args.baseline else run_dir / "given"
    if not args.baseline:
        _run(data, run_dir / "given.json", base, args, False, harness_main)
    try:
        text = comparison_md(read_results(base), read_results(run_dir / "designed"), gains, args.margin)
    except Exception as exc:  # noqa: BLE001 (a failed run: its own message is above)
        print(f"harness: no comparison: {exc}")
        return rc or 1
    return compared(run_dir, base, text, rc)


def write_gains(out: Path, gains: dict[str, float]) -> None:
    from harness.output.results import atomic_write_text
    from harness.system.errors import InputError
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    atomic_write_text(out, json.dumps(gains, indent=1) + "\n")


def drive_main(args: Any, scen: Any, inputs: dict[str, Any], harness_main: Callable[[list[str]], int]) -> int:
    """--for drive: the search of harness/tools/drive_design.py, its gains and report (and with
    --run, the designed and the given scenario run and compared)."""
    from harness.output.results import atomic_write_text, read_results
    from harness.paper import theorem2  # CasADi: not at the parser's import
    from harness.system.errors import InputError
    from harness.tools import drive_design as dd
    drive = scen.data.get("drive", {})
    if "sample_period_s" not in drive:
        raise InputError(f"{scen.source}: --for drive needs a drive.sample_period_s in the scenario")
    if args.max_runs < 1:
        raise InputError(f"--max-runs: expected an integer >= 1, got {args.max_runs!r}")
    data = scen.to_dict()
    q_f = np.asarray(inputs["trajectory"](inputs["T"])[0], dtype=float)   # the reference's end point
    prob = dd.Problem(data, scen.base_dir, inputs["plant"], inputs["controller"], q_f, str(args.plant),
                      str(args.controller))
    res = dd.search(prob, max_runs=args.max_runs, progress=lambda m: print(f"design: {m}", flush=True))
    if res.best is None:
        print(f"harness: no admissible design for the drive of {scen.name} in {res.runs} runs "
              f"({len(res.seen)} candidates)", file=sys.stderr)
        return 1
    b = res.best
    gains = prob.gains(b)
    out = Path(args.out)
    write_gains(out, gains)
    thm_rows = check_design(inputs, gains)
    rep = Path(args.report) if args.report else Path(args.run) if args.run else out.parent
    try:
        rep.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{rep}: cannot write ({exc.strerror or exc})") from None
    designed = {**data, "name": f"{data['name']}-for-drive", "betas": [b.beta],
                "controller": {**data["controller"], **gains}}
    atomic_write_text(rep / "designed.json", json.dumps(designed, indent=1) + "\n")
    atomic_write_text(rep / "design_front.svg", dd.front_figure(res.seen, b, prob))
    atomic_write_text(rep / "design.md", dd.design_md(prob, res, gains, thm_rows, scen.name))
    ok_d, ok_all = theorem2.verdict(thm_rows)
    print(f"scenario {scen.name}: beta = {b.beta:g}, gamma_I x {b.scales['I']:g}, gamma_s x {b.scales['s']:g}, "
          f"gamma_e x {b.scales['e']:g}: max ||q_tilde|| over the last half of T {b.objective:.4g} deg, "
          f"||q_tilde(T)|| {b.q_tilde_T:.4g} deg, {100 * b.saturated:.3g} % saturated, "
          f"{b.kick:.3g} V per encoder count ({res.runs} runs, {res.wall_s:.1f} s"
          + (", the --max-runs budget ended the search)" if res.exhausted else ")"))
    print("Theorem 2's hypotheses " + ("hold for these gains" if ok_all else
          "do not hold for these gains, NOT GUARANTEED: the guarantee is given up (" + theorem2.describe(thm_rows) + ")"))
    print(f"{out}: the gains (a scenario's \"controller\" table; run them at beta = {b.beta:g}: "
          f"{rep / 'designed.json'}); the report: {rep / 'design.md'}")
    if not args.run:
        return 0
    run_dir = Path(args.run)
    rc = _run(designed, run_dir / "designed.json", run_dir / "designed", args, False, harness_main)
    base = Path(args.baseline) if args.baseline else run_dir / "given"
    if not args.baseline:
        _run(data, run_dir / "given.json", base, args, False, harness_main)
    try:
        text = comparison_md(read_results(base), read_results(run_dir / "designed"), gains, 0.0)
    except Exception as exc:  # noqa: BLE001 (a failed run: its own message is above)
        print(f"harness: no comparison: {exc}")
        return rc or 1
    return compared(run_dir, base, text, rc)


def compared(run_dir: Path, base: Path, text: str, rc: int) -> int:
    from harness.output.results import atomic_write_text
    atomic_write_text(run_dir / "comparison.md", text)
    rep = run_dir / "designed" / "report.md"
    if rep.is_file():
        atomic_write_text(rep, rep.read_text() + "\n" + text)
    print(f"comparison: {run_dir / 'comparison.md'}")
    return rc
