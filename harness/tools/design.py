"""Gains that satisfy Theorem 2's hypotheses (35)-(38) for a scenario: ``python -m harness design``.

    python -m harness design [scenario] -o gains.json [--margin 0.1] [--run OUT [--baseline DIR]]

For the scenario's true plant, its controller's nominal model and its reference (harness.paper.theorem2),
every requirement is taken under every reading of the text and every initial error, and the
largest kept: a guarantee must not depend on how a misprint is read. Each gain is then the
scenario's own value where that already satisfies it, else the requirement times (1 + margin).
gamma_0 also keeps (39) for the scenario's betas (beta > sqrt(5 / gamma_0)); beta >= 2 is not a
gain. The output is a JSON object {controller parameter: value}, a scenario's "controller" table
as it is.

With --for-drive: instead, for the scenario's drive (its "drive" table: sample period and
delay), the gains gamma_s1..4, gamma_e1..5 and gamma_I1..5 all scaled by the largest factor
s <= 1 with which the sampled current loop is stable with a margin: the drive's period at most
--drive-fraction (0.5) of the controller's h_lim_hat at every beta (harness/coupling/limits.py's
law on the nominal motor, the FMU's own). Such gains trade Theorem 2's hypotheses for a loop the
drive can run; the run says how well it tracks.

With --run OUT: the scenario with those gains into OUT/designed (checks with
--require-guarantee, not with --for-drive), the scenario as given into OUT/given (or --baseline: an existing results
folder of it), and OUT/comparison.md comparing the two designs (also appended to the designed
run's report.md). The exit status is the designed run's.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from harness import coupling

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


DRIVE_FRACTION = 0.5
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


def drive_gains(inputs: dict[str, Any], period: float, delay: int,
                fraction: float = DRIVE_FRACTION) -> tuple[float, dict[str, float]]:
    """(s, gains): the largest s <= 1 (to 1e-9 relative) with period <= fraction h_lim_hat at every
    beta when SCALED_GAINS are scaled by s, and the scaled gains. gamma_I is not monotone in s (its
    term gamma_I5 / gamma_s^2 grows as s falls): a grid from 1 down to 1e-6 finds the first scale
    that fits, a bisection the edge above it."""
    c = inputs["controller"]

    def fits(s: float) -> bool:
        return all(period <= fraction * h_lim_hat(c, b, delay, s) for b in inputs["betas"])
    grid = np.geomspace(1.0, 1e-6, 601)
    ok = [k for k, g in enumerate(grid) if fits(float(g))]
    if not ok:
        raise ValueError(f"no scale of the gains in [1e-6, 1] makes the sampled loop stable at {period:g} s")
    k = ok[0]
    s = float(grid[k])
    if k > 0:
        lo, hi = s, float(grid[k - 1])
        while hi / lo > 1.0 + 1e-9:
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        s = lo
    return s, {g: s * float(c[g]) for g in SCALED_GAINS}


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
    c_rows = []
    for c in designed.cases:
        o = names.get(c.name)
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
    sp = sub.add_parser("design", help="gains that satisfy Theorem 2's hypotheses (35)-(38) (harness/tools/design.py)",
                        description=" ".join(__doc__.split("\n\n")[i] for i in (0, 2)).replace(
                            ": ``python -m harness design``.", ".") + " See harness/tools/design.py.")
    sp.add_argument("scenario", nargs="?", help="scenario file (default: the paper's)")
    sp.add_argument("-o", "--out", metavar="GAINS.json", required=True, help="the gains to write")
    sp.add_argument("--margin", type=float, default=MARGIN,
                    help=f"a gain that must change becomes its requirement x (1 + margin) (default {MARGIN})")
    sp.add_argument("--for-drive", action="store_true",
                    help="gains the scenario's drive can run: gamma_s, gamma_e, gamma_I scaled down until its sample "
                         "period is at most --drive-fraction of h_lim_hat (Theorem 2's hypotheses then fail)")
    sp.add_argument("--drive-fraction", type=float, default=DRIVE_FRACTION,
                    help=f"with --for-drive: the period as a fraction of h_lim_hat (default {DRIVE_FRACTION})")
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
    if getattr(args, "for_drive", False):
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
    """--for-drive: the gains scaled for the scenario's drive, written (and with --run, run and compared)."""
    from harness.output.results import read_results
    from harness.system.errors import InputError
    drive = scen.data.get("drive", {})
    if "sample_period_s" not in drive:
        raise InputError(f"{scen.source}: --for-drive needs a drive.sample_period_s in the scenario")
    if not (0 < args.drive_fraction <= 1):
        raise InputError(f"--drive-fraction: expected a number in (0, 1], got {args.drive_fraction!r}")
    period, delay = float(drive["sample_period_s"]), int(drive.get("delay_samples", 0))
    try:
        s, gains = drive_gains(inputs, period, delay, args.drive_fraction)
    except ValueError as exc:
        raise InputError(f"{scen.source}: {exc}") from None
    out = Path(args.out)
    write_gains(out, gains)
    worst = min(h_lim_hat(inputs["controller"], b, delay, s) for b in inputs["betas"])
    print(f"scenario {scen.name}: gamma_s1..4, gamma_e1..5, gamma_I1..5 x {s:.6g}: h_lim_hat = {worst:.4g} s "
          f"(the drive's period {period:g} s is {period / worst:.3g} of it{', one-sample delay' if delay else ''}); "
          f"Theorem 2's hypotheses are not checked for them")
    print(f"{out}: the gains (a scenario's \"controller\" table)")
    if not args.run:
        return 0
    run_dir = Path(args.run)
    run_dir.mkdir(parents=True, exist_ok=True)
    data = scen.to_dict()
    designed = {**data, "name": f"{data['name']}-for-drive", "controller": {**data["controller"], **gains}}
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
