"""Command line of the harness: ``python -m harness <command> ...`` (see ``--help``)."""
from __future__ import annotations

import argparse
import importlib
import inspect
import math
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

from harness import coupling
from harness.system.errors import InputError, MasterError, RunError
from harness.system.paths import RESULTS, add_fmu_arguments, resolve_fmu_arguments
from harness.output.results import ResultsError, remove_stale
from harness.execution.scenario import PAPER_SCENARIO, ScenarioError
from harness.execution.sweep import Interrupted
from harness.campaign.spec import CampaignError
from harness.system.trajectory import TrajectoryError

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
DEFAULT_RESULTS = RESULTS

DESCRIPTION = """\
Co-simulation harness for the two-link electrically driven robot arm (dist/rled_plant.fmu) under
the observer-based robust controller of Oya, Su, Kobayashi (IEEE T-RO 2004,
dist/oya_controller.fmu). It couples the two FMUs with fmpy, FMI 2.0 by default or FMI 3.0
(--fmi 3: dist/*_fmi3.fmu; --plant/--controller take either version, a mixed pair too),
reproduces the paper's Section IV, and checks the paper's guarantees (error bound (40), Remark 2, Corollary 1, (39),
agreement with an independent monolithic solution)."""

COMMANDS = """\
commands (python -m harness COMMAND --help for each one's options):
  paper     the whole of Section IV (harness/scenarios/paper.json: 3 initial errors x
            beta in {2, 4, 10}, T = 5 s) into results/paper/, then the checks, the plots and
            results/paper/report.md (and checks.json). With the explicit coupling beta = 10
            needs ~1.3e7 steps of 0.39 us per case; --coupling newton is much faster
            (python -m harness bench measures both).
  main      the same as paper (what ./build.sh run calls).
  run       any scenario file (JSON or TOML; see harness/execution/scenario.py for every key) into
            results/<scenario name>/ or -o OUT, then the checks, plots and report.
  check     the checks of an existing results folder; prints the table (writes nothing but
            a --junit file).
  report    the checks, plots and report.md of an existing results folder again.
  bench     the masters compared on the same FMUs (us/step, ratios), the FMUs' compute against
            its floor, and the whole paper end to end, into results/bench.json.
  ssp       one case as an SSP 1.0 archive with both FMUs and every parameter value.
  crosscheck  both FMUs' results in the FMI Cross-Check layout (fmus/<2.0|3.0>/cs/<platform>/...):
            the FMU, _in.csv, _ref.csv, _ref.opt and a ReadMe per FMU.
  campaign  a robustness campaign: the spec's uncertainty set (payload, parameters, initial
            errors) sampled, every run on Dask (a local cluster or --scheduler), resumable;
            samples.csv, the worst case, report.md.
  design    the smallest gains that satisfy Theorem 2's hypotheses (35)-(38) for a scenario
            under every reading of the text, as a "controller" table (-o gains.json); with
            --run OUT, the scenario run with them and with its own gains, compared; with
            --for drive, gains for the scenario's drive found by runs of its sampled loop.
  map       the sampled loop over a grid of sample periods x beta, each cell a short run on
            the scenario's drive, with the stability boundary predicted from the linearised
            loop: OUT/map.svg, map.csv, map.md."""

SCHEMES = """\
coupling schemes (--coupling): gauss-seidel (default, explicit, h <= h_lim), jacobi (libcosim's,
h <= about h_lim/2), newton (strong coupling with rollback, error-controlled macro steps:
--rtol, --atol)."""

EXAMPLES = """\
examples:
  python -m harness paper                        # everything (the explicit master)
  python -m harness paper --coupling newton      # the same with the Newton master, much faster
  python -m harness paper --T 0.2 -o /tmp/quick  # a quick look: first 0.2 s only
  python -m harness paper --fmi 3                # the same with the FMI 3.0 FMUs (bitwise the same CSVs)
  python -m harness run my.json --betas 2,4 --cases zero
  python -m harness check results/paper"""

EXIT_RUN = """\
exit status:
  0  every check passed (the observed ones; with --require-guarantee Theorem 2's hypotheses
     (35)-(38) too)
  1  a check failed, the checks are unavailable, or the run failed
  2  bad input: a missing, corrupt or wrong FMU (e.g. --plant and --controller swapped), a bad
     scenario file or option, a step h above the stability limit h_lim, an unwritable output
     folder; one line on stderr says what and where
  130 interrupted (Ctrl-C): the cases that finished are named, no summary.json is written"""

EXIT_CHECK = """\
exit status:
  0  every check passed (the observed ones; with --require-guarantee Theorem 2's hypotheses
     (35)-(38) too)
  1  a check failed or the checks are unavailable
  2  bad input: not a results folder (no summary.json), or a corrupt one"""

EPILOG = "\n\n".join((COMMANDS, SCHEMES, EXAMPLES, EXIT_RUN))   # python -m harness --help
RUN_EPILOG = "\n\n".join((SCHEMES, EXAMPLES, EXIT_RUN))         # run, paper, main


JUNIT_HELP = ("also write the run's cases and checks as JUnit XML to FILE (for CI test reports; written "
              "atomically, also when the run stops early)")
REQUIRE_HELP = ("exit 1 also when Theorem 2's hypotheses (35)-(38) fail (by default the observed checks "
                "alone decide the exit status)")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        sys.stderr.write(f"harness: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(EXIT_BAD_INPUT)


def _betas(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--betas: expected numbers separated by commas, got {text!r}") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"--betas: expected positive finite numbers, got {text!r}")
    return vals


def _positive(name: str):  # noqa: ANN202
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name}: expected a positive finite number, got {text!r}")
        return v
    return conv


def _jobs(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jobs: expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"--jobs: at least 1, got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    # the console script of pyproject.toml names itself in the usage lines
    prog = "rled-harness" if Path(sys.argv[0]).name == "rled-harness" else "python -m harness"
    p = _Parser(prog=prog, description=DESCRIPTION, epilog=EPILOG,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", action="store_true", help="show Python tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="command", parser_class=_Parser)
    sub.required = True

    def run_options(sp: argparse.ArgumentParser, default_out: str) -> None:
        sp.add_argument("-o", "--out", metavar="OUT", help=f"results folder (default: {default_out})")
        add_fmu_arguments(sp)
        sp.add_argument("--T", type=_positive("--T"), metavar="SECONDS", help="override the horizon T")
        sp.add_argument("--betas", type=_betas, metavar="B1,B2,...", help="override the betas, e.g. 2,4,10")
        sp.add_argument("--cases", metavar="NAME,...", help="run only these initial-error cases, e.g. zero,caption")
        sp.add_argument("--h", type=_positive("--h"), metavar="SECONDS",
                        help="communication step (refused above h_lim unless --allow-unstable-step); with "
                             "--coupling newton a fixed macro step of any size")
        sp.add_argument("--h-fraction", type=_positive("--h-fraction"), metavar="F",
                        help="communication step as a fraction of h_lim (default 0.5)")
        sp.add_argument("--allow-unstable-step", action="store_true",
                        help="run even with h above h_lim (the loop then diverges; for demonstrations)")
        sp.add_argument("-j", "--jobs", type=_jobs, metavar="N",
                        help="parallel worker processes (default: the available cores)")
        g = sp.add_mutually_exclusive_group()
        g.add_argument("--progress", dest="progress", action="store_true", default=None,
                       help="show progress on stderr even when it is not a terminal")
        g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
        sp.add_argument("--coupling", choices=coupling.NAMES,
                        help="coupling scheme (default: the scenario's, gauss-seidel): explicit Gauss-Seidel "
                             "below h_lim; Jacobi (libcosim's) below about h_lim/2; newton: strong coupling "
                             "with rollback, error-controlled macro steps (--rtol, --atol)")
        sp.add_argument("--rtol", type=_positive("--rtol"), metavar="R",
                        help="with --coupling newton: the relative tolerance of the error-controlled macro "
                             "steps (default: the scenario's step.rtol, 1e-3)")
        sp.add_argument("--atol", type=_positive("--atol"), metavar="A",
                        help="with --coupling newton: the absolute tolerance, times each signal's scale "
                             "(default: the scenario's step.atol, 1e-6)")
        sp.add_argument("--loop", choices=coupling.LOOPS,
                        help="the compiled stepping loop (default) or the pure Python "
                             "reference loop (bitwise the same results)")
        sp.add_argument("--no-check", action="store_true", help="only simulate: no checks, plots or report")
        sp.add_argument("--checks-workers", type=_jobs, metavar="N", help="processes for the checks (default: --jobs)")
        sp.add_argument("--require-guarantee", action="store_true", help=REQUIRE_HELP)
        sp.add_argument("--junit", metavar="FILE", help=JUNIT_HELP)
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)

    sp = sub.add_parser("run", help="run a scenario file, then check, plot, report",
                        description="Run every case of a scenario file, then the checks, plots and report.",
                        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=RUN_EPILOG)
    sp.add_argument("scenario", help="scenario file (.json or .toml)")
    run_options(sp, "results/<scenario name>")
    for name, text in (("paper", "the paper's Section IV into results/paper, then check, plot, report"),
                       ("main", "the same as paper (./build.sh run)")):
        sp = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".",
                            formatter_class=argparse.RawDescriptionHelpFormatter, epilog=RUN_EPILOG)
        run_options(sp, "results/paper")
    for name, text in (("check", "run the checks on a results folder (read-only)"),
                       ("report", "checks, plots and report.md of a results folder again")):
        sp = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".",
                            formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXIT_CHECK)
        sp.add_argument("results", help="results folder (with summary.json)")
        sp.add_argument("--checks-workers", type=_jobs, metavar="N", help="processes for the checks")
        sp.add_argument("--require-guarantee", action="store_true", help=REQUIRE_HELP)
        sp.add_argument("--junit", metavar="FILE", help=JUNIT_HELP)
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    sp = sub.add_parser("bench", help="benchmark the masters (harness/tools/bench.py; -h for its options)",
                        add_help=False)
    sp.add_argument("bench_args", nargs=argparse.REMAINDER)
    from harness.tools import ssp  # the ssp subcommand
    ssp.add_parser(sub, _Parser, argparse.SUPPRESS)
    from harness.tools import design
    design.add_parser(sub, argparse.SUPPRESS)
    from harness.tools import stability_map
    stability_map.add_parser(sub, argparse.SUPPRESS)
    from harness.tools import crosscheck
    crosscheck.add_parser(sub, argparse.SUPPRESS)
    from harness.campaign import command as campaign_command
    campaign_command.add_parser(sub, _Parser)
    return p


# ---------------------------------------------------------------------------------------- checks

class ChecksUnavailable(Exception):
    pass


def load_checks() -> Any:
    """The checks module (harness/paper/checks.py), imported lazily."""
    try:
        checks = importlib.import_module("harness.paper.checks")
    except ModuleNotFoundError as exc:
        if exc.name in ("harness.paper.checks",):
            raise ChecksUnavailable("harness/paper/checks.py is not there") from None
        raise ChecksUnavailable(f"harness/paper/checks.py cannot be imported: {exc}") from None
    except Exception as exc:  # noqa: BLE001 (a broken checks module is not the user's input)
        raise ChecksUnavailable(f"harness/paper/checks.py cannot be imported: {type(exc).__name__}: {exc}") from None
    if not callable(getattr(checks, "run_checks", None)):
        raise ChecksUnavailable("harness/paper/checks.py has no run_checks(results)")
    return checks


def run_checks(results: Any, workers: int = 1, executor: Any = None,
               ready: Any = None) -> tuple[Any, list | None, str | None]:
    """(module, checks, note): checks None and a note when they are unavailable or crash.
    executor: a process pool the checks may use (for the monolithic solves); ready: called with
    a check computed ahead of the others (the bound's), if the checks module offers it."""
    try:
        mod = load_checks()
    except ChecksUnavailable as exc:
        return None, None, str(exc)
    fn = mod.run_checks
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    kwargs: dict[str, Any] = {}
    if "workers" in params:
        kwargs["workers"] = workers
    if "executor" in params and executor is not None:
        kwargs["executor"] = executor
    if "ready" in params and ready is not None:
        kwargs["ready"] = ready
    try:
        checks = fn(results, **kwargs)
    except (ResultsError, MasterError):
        raise
    except Exception as exc:  # noqa: BLE001
        if _DEBUG:
            traceback.print_exc()
        return mod, None, f"the checks crashed: {type(exc).__name__}: {exc}"
    return mod, list(checks), None


def print_checks(checks: list | None, note: str | None, stream: Any = None,
                 require_guarantee: bool = False) -> None:
    from harness.output import verdict as words
    stream = stream or sys.stdout
    if checks is None:
        return
    w = max([len(c.name) for c in checks] + [5])
    ww = max(len(words.word(c, require_guarantee)) for c in checks)
    stream.write("\nchecks:\n")
    for c in checks:
        stream.write(f"  {words.word(c, require_guarantee):<{ww}}  {c.name:<{w}}  {c.detail}\n")
    n_fail = sum(1 for c in checks if not c.passed)
    stream.write(f"{len(checks) - n_fail} of {len(checks)} checks pass\n")
    if not require_guarantee and any(words.word(c) == words.NOT_GUARANTEED for c in checks):
        stream.write("Theorem 2's hypotheses do not hold: the bound (40), Remark 2 and Corollary 1 were observed on "
                     "these runs, not guaranteed (exit status from the observed checks unless --require-guarantee)\n")
    stream.flush()


def add_junit_checks(checks: list | None, note: str | None, require_guarantee: bool) -> None:
    """The check rows into the current suite of the --junit report, if there is one."""
    from harness.output import junit
    rep = junit.active()
    if rep is not None:
        rep.add_checks(rep.suites[-1] if rep.suites else rep.suite("checks"), checks, note, require_guarantee)


def junit_suite(name: str) -> Any:
    """A new suite of the --junit report (None without --junit)."""
    from harness.output import junit
    rep = junit.active()
    return rep.suite(name) if rep is not None else None


def verdict(checks: list | None, note: str | None, require_guarantee: bool = False) -> int:
    """EXIT_OK when every observed check passes (and, with require_guarantee, Theorem 2's
    hypotheses hold too)."""
    from harness.output.verdict import failed as failed_rows
    if checks is None:
        sys.stderr.write(f"harness: checks unavailable: {note}\n")
        return EXIT_FAIL
    failed = [c.name for c in failed_rows(checks, require_guarantee)]
    if not failed:
        return EXIT_OK
    sys.stderr.write(f"harness: {len(failed)} check(s) failed: {', '.join(failed)}\n")
    return EXIT_FAIL


def warm_up() -> threading.Thread:
    """Start importing what the checks need and building the monolithic model's functions
    (0.13 s in one timeline of a paper run) in a thread of this process while the workers simulate;
    cmd_run joins it before finish() forks its own workers, which then inherit them. Failures
    are ignored here: the checks report them."""
    def work() -> None:
        try:
            load_checks()
            importlib.import_module("harness.paper.monolithic").warm()
        except Exception:  # noqa: BLE001
            pass

    th = threading.Thread(target=work, name="harness-warm-up", daemon=True)
    th.start()
    return th


def _plots(results: Any, out: Path, checks: list | None, parts: tuple[str, ...]) -> tuple[list, str | None]:
    """(plots, error line): plots must not hide the verdict."""
    from harness.output.plots import make_plots
    try:
        return make_plots(results, out, checks, parts), None
    except Exception as exc:  # noqa: BLE001
        if _DEBUG:
            traceback.print_exc()
        return [], f"harness: plots failed: {type(exc).__name__}: {exc}\n"


# figures that need no check result: drawn in the workers while the checks run, one task each,
# the longest first
EARLY_PARTS = (("inputs",), ("q_tilde",), ("trajectory",), ("drive",))


def finish(out: Path, workers: int, write: bool = True, require_guarantee: bool = False,
           recorded: dict[str, Any] | None = None) -> int:
    """Checks (and, with write, plots and report) of a results folder; the exit status.

    With workers > 1 the checks' monolithic solves and the figures that need no check result
    run in a pool of forked workers while this process computes the bound (40), draws its
    figures and checks Theorem 2's hypotheses: the data are read once, before the fork.
    recorded: the rows the run has just written to the CSVs, by case name (not read back)."""
    from harness.output.results import read_results
    results = read_results(out, recorded)
    if write:
        from harness.output.plots import remove_figures
        remove_figures(out, results)
    errors: list[str] = []
    plots: list = []
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        for c in results.cases:
            c.data  # noqa: B018 (loaded here, inherited by the workers)
        # imported before the fork (this process needs CasADi for the bound anyway), so that the
        # workers inherit them
        try:
            load_checks()
            importlib.import_module("harness.paper.monolithic").warm()
        except Exception:  # noqa: BLE001 (run_checks reports an unavailable checks module)
            pass
        drawn: list[tuple[list, str | None]] = []

        def draw_bound(check: Any) -> None:  # here, while the workers solve and draw
            drawn.append(_plots(results, out, [check], ("bound",)))

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as ex:
            early = [ex.submit(_plots, results, out, None, parts) for parts in EARLY_PARTS] if write else []
            mod, checks, note = run_checks(results, workers, executor=ex, ready=draw_bound if write else None)
            print_checks(checks, note, require_guarantee=require_guarantee)
            if write:
                if checks is not None and not drawn:  # a checks module without the ready hook
                    drawn.append(_plots(results, out, checks, ("bound",)))
                for f in early:
                    try:
                        got = f.result()
                    except Exception as exc:  # noqa: BLE001 (e.g. a worker killed)
                        got = ([], f"harness: plots failed: {type(exc).__name__}: {exc}\n")
                    drawn.append(got)
                for got in drawn:
                    plots += got[0]
                    errors += [got[1]] if got[1] else []
    else:
        mod, checks, note = run_checks(results, workers)
        print_checks(checks, note, require_guarantee=require_guarantee)
        if write:
            plots, err = _plots(results, out, checks, ("trajectory", "q_tilde", "bound", "inputs", "drive"))
            errors += [err] if err else []
    add_junit_checks(checks, note, require_guarantee)
    if write:
        from harness.output.plots import in_report_order
        from harness.output.report import write_report
        for e in errors:
            sys.stderr.write(e)
        from harness.output.results import write_checks
        write_checks(out, checks, note, require_guarantee)
        rep = write_report(results, checks, note, in_report_order(plots), require_guarantee=require_guarantee)
        print(f"report: {rep}")
    return verdict(checks, note, require_guarantee)


# ------------------------------------------------------------------------------------------- run

def prepare_out(out: Path) -> None:
    """Create the results folder and make sure it can be written; InputError otherwise."""
    not_a_campaign(out)   # (its summary.json and report.md would be overwritten)
    try:
        if out.exists() and not out.is_dir():
            raise InputError(f"{out}: the output folder is a file")
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", suffix=".tmp", dir=out)
        os.close(fd)
        os.unlink(tmp)
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"{out}: cannot write the output folder ({exc.strerror or exc})") from None
    remove_stale(out)
    try:
        (out / "report.md").unlink()
    except FileNotFoundError:
        pass


def remove_temp(out: Path) -> None:
    for p in out.glob(".*.tmp"):
        try:
            p.unlink()
        except OSError:
            pass


def print_plans(scen: Any, plans: list, fmus: dict[str, Any], jobs: int, cores: int, out: Path) -> None:
    """The run's header: what each case will do. A fixed-step scheme's steps are known now; a
    variable-step one's are not (its h is a cap; the steps taken are printed per case when it
    ends)."""
    fixed = [coupling.scheme(p.coupling).fixed_steps for p in plans]
    if all(fixed):
        steps = f"{sum(p.n_steps for p in plans):,} steps"
    else:
        steps = ("variable steps up to a cap h (the steps taken are printed per case when it ends)" if not any(fixed)
                 else f"{sum(p.n_steps for p, f in zip(plans, fixed) if f):,} fixed steps and variable ones")
    print(f"scenario {scen.name} ({scen.source}): {len(plans)} case(s), T = {scen.T:g} s, {steps}, "
          f"{jobs} worker(s) on {cores} core(s) -> {out}")
    print("FMUs: " + ", ".join(f"{k} FMI {f['fmiVersion']} ({f['path']})" for k, f in fmus.items() if k != "order"))
    notes = list(dict.fromkeys(p.step_note for p in plans))
    if len(notes) == 1:   # the same for every case (e.g. the Newton master's): once
        print(f"step: {notes[0]}")
    for p, f in zip(plans, fixed):
        step = (f"h = {p.h * 1e6:8.4f} us  steps = {p.n_steps:,}" if f
                else f"h <= {p.h * 1e6:g} us (cap)")
        print(f"  {p.name:<20} beta = {p.beta:<5g} h_lim = {p.h_lim * 1e6:8.4f} us  {step}"
              + (f"  ({p.step_note})" if len(notes) > 1 else ""))
    sys.stdout.flush()


def steps_taken(s: dict[str, Any]) -> str:
    """'N steps' of a finished case ('N macro steps (k rejected)' for a variable-step scheme)."""
    if coupling.scheme(s["coupling"]).fixed_steps:
        return f"{int(s['n_steps']):,} steps"
    rej = int((s.get("counts") or {}).get("rejections", 0))
    return f"{int(s['n_steps']):,} macro steps" + (f" ({rej:,} rejected)" if rej else "")


def cmd_run(args: argparse.Namespace, scenario_path: Path | None, default_name: str | None) -> int:
    from harness.system import pair
    from harness.execution import planning
    from harness.output.results import atomic_write_bytes, write_summary
    from harness.execution.scenario import load_scenario
    from harness.execution.sweep import available_cores, run_sweep

    scen = load_scenario(scenario_path)
    scen = scen.with_overrides(T=args.T, betas=args.betas,
                               cases=[c for c in args.cases.split(",") if c] if args.cases else None,
                               h=args.h, h_fraction=args.h_fraction,
                               allow_unstable=True if args.allow_unstable_step else None,
                               coupling=args.coupling, rtol=args.rtol, atol=args.atol)
    out = Path(args.out) if args.out else DEFAULT_RESULTS / (default_name or scen.name)
    suite = junit_suite(f"run {scen.name}" if args.command == "run" else args.command)
    if suite is not None:
        suite.prop("scenario", scen.source)
        suite.prop("results", out)
    fmus = pair.check_fmus(args.plant, args.controller)
    prepare_out(out)
    traj_file = None
    if scen.data["trajectory"]["type"] == "csv":
        src = Path(scen.data["trajectory"]["path"])
        try:
            atomic_write_bytes(out / "trajectory.csv", src.read_bytes())
        except OSError as exc:
            raise InputError(f"{src}: cannot read the trajectory file ({exc.strerror or exc})") from None
        traj_file = "trajectory.csv"
    plans = planning.make_plans(scen, out, args.plant, args.controller, trajectory_file=traj_file,
                              loop=args.loop)
    cores = available_cores()
    jobs = args.jobs or cores
    jobs = max(1, min(jobs, len(plans)))
    print_plans(scen, plans, fmus, jobs, cores, out)
    for msg in dict.fromkeys(w for p in plans for w in p.warnings):
        sys.stderr.write(f"harness: warning: {msg}\n")
    t0 = time.perf_counter()
    warm: list[threading.Thread] = []
    recorded: dict[str, Any] | None = None if args.no_check else {}
    if suite is not None:
        suite.prop("coupling", plans[0].coupling)
        for k, f in fmus.items():
            if k != "order":
                suite.prop(f"{k} FMU", f"{f['path']} (FMI {f['fmiVersion']})")
    try:
        summaries = run_sweep(plans, jobs, args.progress,
                              on_started=None if args.no_check or jobs < 2 else lambda: warm.append(warm_up()),
                              rows=recorded)
    except Interrupted as exc:
        if suite is not None:
            from harness.output.junit import Case
            for name in exc.finished:
                suite.add(Case(name, "simulation", output="finished before the interruption"))
            for name in exc.unfinished:
                suite.add(Case(name, "simulation", error="not finished: interrupted"))
        raise
    finally:
        remove_temp(out)  # a terminated worker may leave a temporary file behind
        for th in warm:
            th.join()
    wall = time.perf_counter() - t0
    write_summary(out, scen.to_dict(), summaries, fmus=fmus, wall_s=wall, jobs=jobs, cores=cores,
                  coupling=coupling.scheme(plans[0].coupling).description)
    for s in summaries:
        ex = s["extrema"]
        print(f"  {s['name']:<20} max ||q_tilde|| = {ex['max_q_tilde_norm_deg']:8.4f} deg at t = "
              f"{ex['t_max_q_tilde_norm']:.4g} s, ||q_tilde(T)|| = {ex['q_tilde_norm_T_deg']:.4g} deg, "
              f"{steps_taken(s)}, {s['wall_s']:.1f} s ({s['us_per_step']:.2f} us/"
              f"{'step' if coupling.scheme(s['coupling']).fixed_steps else 'macro step'})")
    if suite is not None:
        from harness.output.junit import Case
        for s in summaries:
            ex = s["extrema"]
            suite.add(Case(s["name"], "simulation", time_s=s["wall_s"],
                           output=f"beta = {s.get('beta', '')}, max ||q_tilde|| = {ex['max_q_tilde_norm_deg']:.6g} deg, "
                                  f"||q_tilde(T)|| = {ex['q_tilde_norm_T_deg']:.6g} deg"))
    taken = sum(int(s["n_steps"]) for s in summaries)
    print(f"co-simulation wall time: {wall:.1f} s ({len(plans)} cases, {taken:,} steps taken, {jobs} worker(s))")
    sys.stdout.flush()
    if args.no_check:
        return EXIT_OK
    return finish(out, args.checks_workers or jobs, require_guarantee=args.require_guarantee, recorded=recorded)


def not_a_campaign(folder: Path) -> None:
    """InputError for a campaign's folder given to check or report (which read a run's results)."""
    from harness.campaign.store import META
    if (folder / META).is_file():
        raise InputError(f"{folder}: a campaign folder (its report is {folder / 'report.md'}), not the results "
                         "folder of a run")


_DEBUG = False
_FORK_HOOK = False


def _stop_on_sigterm() -> Any:
    """SIGTERM (a CI job cancelled or timed out) stops the command as Ctrl-C does, so that the
    results folder and the --junit file are left as after Ctrl-C; forked workers keep the default
    (they die at once, as the sweep expects). The previous handler, to restore."""
    global _FORK_HOOK
    if threading.current_thread() is not threading.main_thread():
        return signal.getsignal(signal.SIGTERM)
    if not _FORK_HOOK:
        os.register_at_fork(after_in_child=lambda: signal.signal(signal.SIGTERM, signal.SIG_DFL))
        _FORK_HOOK = True

    def stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)


def _restore_sigterm(previous: Any) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def main(argv: Sequence[str] | None = None) -> int:
    global _DEBUG
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["bench"]:  # its own options (argparse's REMAINDER would not pass --help on)
        from harness.tools import bench
        try:
            return bench.main(argv[1:])
        except SystemExit as exc:   # its --help, or a bad option (argparse's exit 2)
            return int(exc.code or 0)
        except (MasterError, ValueError, OSError) as exc:
            sys.stderr.write(f"harness: error: {exc}\n")
            return EXIT_BAD_INPUT
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    _DEBUG = bool(getattr(args, "debug", False))
    if hasattr(args, "fmi"):   # every command that takes --plant / --controller
        resolve_fmu_arguments(args)
    from harness.output import junit
    previous = _stop_on_sigterm()
    try:
        report = junit.begin(getattr(args, "junit", None))
    except OSError as exc:  # before the run, not after it
        _restore_sigterm(previous)
        sys.stderr.write(f"harness: error: {args.junit}: cannot write the JUnit file ({exc.strerror or exc})\n")
        return EXIT_BAD_INPUT
    error: str | None = None
    try:
        rc, error = _dispatch(args, parser)
        outer = junit.active()
        if report is None and error is not None and outer is not None:  # a run of design --run
            outer.add_error(error)
    finally:
        _restore_sigterm(previous)
        try:
            junit.end(report, error)
        except OSError as exc:
            sys.stderr.write(f"harness: error: {report.path if report else ''}: cannot write the JUnit file "
                             f"({exc.strerror or exc})\n")
            rc = EXIT_BAD_INPUT
    return rc


def _dispatch(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[int, str | None]:
    """(exit status, the one line of a command that stopped early)."""
    try:
        if args.command == "run":
            return cmd_run(args, Path(args.scenario), None), None
        if args.command in ("paper", "main"):
            return cmd_run(args, PAPER_SCENARIO, "paper"), None
        if args.command in ("check", "report"):
            not_a_campaign(Path(args.results))
        if args.command == "check":
            from harness.output.results import read_results
            junit_suite(f"check {args.results}")
            results = read_results(args.results)
            _, checks, note = run_checks(results, args.checks_workers or 1)
            print_checks(checks, note, require_guarantee=args.require_guarantee)
            add_junit_checks(checks, note, args.require_guarantee)
            return verdict(checks, note, args.require_guarantee), None
        if args.command == "report":
            junit_suite(f"report {args.results}")
            return finish(Path(args.results), args.checks_workers or 1, require_guarantee=args.require_guarantee), None
        if args.command == "design":
            from harness.tools import design
            return design.cli_main(args, main), None
        if args.command == "map":
            from harness.tools import stability_map
            return stability_map.cli_main(args), None
        if args.command == "ssp":
            from harness.tools import ssp
            return ssp.cli_main(args), None
        if args.command == "crosscheck":
            from harness.tools import crosscheck
            return crosscheck.cli_main(args), None
        if args.command == "campaign":
            from harness.campaign import command as campaign_command
            return campaign_command.cli_main(args), None
        parser.error(f"unknown command {args.command!r}")
    except (InputError, ScenarioError, ResultsError, TrajectoryError, CampaignError) as exc:
        if _DEBUG:
            traceback.print_exc()
        sys.stderr.write(f"harness: error: {exc}\n")
        return EXIT_BAD_INPUT, f"error: {exc}"
    except RunError as exc:
        if _DEBUG:
            traceback.print_exc()
        sys.stderr.write(f"harness: run failed: {exc}\n")
        return EXIT_FAIL, f"run failed: {exc}"
    except Interrupted as exc:
        sys.stderr.write(f"\nharness: {exc}\n")
        return EXIT_INTERRUPTED, str(exc)
    except KeyboardInterrupt:
        sys.stderr.write("\nharness: interrupted\n")
        return EXIT_INTERRUPTED, "interrupted"
    except Exception as exc:  # noqa: BLE001
        if _DEBUG:
            traceback.print_exc()
        sys.stderr.write(f"harness: internal error: {type(exc).__name__}: {exc} (--debug shows the traceback)\n")
        return EXIT_FAIL, f"internal error: {type(exc).__name__}: {exc}"
    return EXIT_OK, None
