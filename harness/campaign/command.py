"""The ``campaign`` subcommand's arguments (harness/cli.py adds it and maps its errors)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from harness import coupling
from harness.system.paths import add_fmu_arguments

HELP = "a robustness campaign: a spec's uncertainty set sampled, run on Dask, resumable"
EPILOG = """\
SPEC (TOML or JSON; every key in harness/campaign/spec.py), e.g.:
  base = "paper"
  samples = 1000
  seed = 7
  method = "sobol"          # sobol | lhs | random
  betas = [2, 10]
  [plant]
  m_e = { uniform = [1.0, 3.0] }
  "R[1]" = { relative = 0.2 }
  [case]
  q_tilde0_deg = { uniform = [[-5, -5], [5, 5]] }
  [worst_case]              # the local search of the box after the samples
  metric = "q_tilde_T_deg"  # its objective: ||q_tilde(T)|| (default; max ||q_tilde|| would be
                            # the initial error), or max_q_tilde_deg, peak_u_P_V, peak_I_P_A

OUT: campaign.json, runs/ (one file per finished run), samples.csv, worst_case.json,
summary.json, report.md and its figures. Rerunning the same command (or --resume) on the same
OUT skips the finished runs; another spec on that OUT is refused, and so is a folder holding a
run's results (summary.json, report.md).

Cluster: by default a local Dask cluster, one worker process per core. On an existing cluster:
  dask scheduler --host 127.0.0.1 --port 8786        # then, per machine:
  dask worker tcp://127.0.0.1:8786 --nworkers 1 --nthreads 1   # in this repository's .venv
  python -m harness campaign spec.toml -o OUT --scheduler tcp://127.0.0.1:8786
A cluster behind TLS (mutual: every certificate signed by one CA; docs/security.md):
  dask scheduler --protocol tls --tls-ca-file ca.pem --tls-cert sched.pem --tls-key sched.key
  dask worker tls://HOST:8786 --tls-ca-file ca.pem --tls-cert worker.pem --tls-key worker.key
  python -m harness campaign spec.toml -o OUT --scheduler tls://HOST:8786 \\
      --tls-ca-file ca.pem --tls-cert client.pem --tls-key client.key
The FMUs travel to the workers as bytes; the workers need this repository's harness
(the same environment, ./build.sh run once there), no shared filesystem.

exit status: 0 done, 1 a run failed to be collected, 2 bad spec or option, 130 interrupted
(OUT stays resumable)."""


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"at least 1, got {v}")
    return v


def add_parser(sub: Any, parser_class: type) -> None:
    sp = sub.add_parser("campaign", help=HELP, description=HELP[0].upper() + HELP[1:] + ".", epilog=EPILOG,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sp.add_argument("spec", help="campaign spec (.toml or .json)")
    sp.add_argument("-o", "--out", metavar="OUT", required=True, help="campaign folder (resumed when it exists)")
    sp.add_argument("--workers", type=_count, metavar="N", help="local Dask worker processes (default: the cores)")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="an existing Dask scheduler (tcp://host:port, tls://host:port, or its scheduler file .json)")
    sp.add_argument("--tls-ca-file", metavar="PEM", help="TLS: the CA certificate of the cluster (with tls://)")
    sp.add_argument("--tls-cert", metavar="PEM", help="TLS: this client's certificate (signed by that CA)")
    sp.add_argument("--tls-key", metavar="PEM", help="TLS: this client's private key (if not in --tls-cert's file)")
    sp.add_argument("--coupling", choices=coupling.NAMES, help="coupling scheme (default: the spec's, newton)")
    sp.add_argument("--resume", action="store_true", help="resume OUT (the default when OUT holds this campaign)")
    sp.add_argument("--bound", action=argparse.BooleanOptionalAction, default=None,
                    help="the bound's delta for every run (analysis.bound; about 1 s per sample)")
    sp.add_argument("--theorem2", action=argparse.BooleanOptionalAction, default=None,
                    help="Theorem 2's hypotheses for every run (analysis.theorem2; about 2 s per sample)")
    sp.add_argument("--no-analysis", action="store_true", help="only the runs and samples.csv")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="progress on stderr even when it is not a terminal")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    add_fmu_arguments(sp)
    sp.add_argument("--junit", metavar="FILE",
                    help="also write the campaign as JUnit XML to FILE: a testcase per beta and per run that did "
                         "not end ok (written atomically, also when the campaign stops early)")
    sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def junit_cases(suite: Any, out: Path) -> None:
    """The campaign's testcases: one per beta (its counts) and one per run that did not end ok,
    from OUT/samples.csv. A diverged or failed run is a finding of the campaign, not a failure of
    the command (it exits 0): its testcase passes, its status and reason in the output (in lower
    case: FAIL is the word of what exits 1)."""
    import csv
    from harness.output.junit import Case
    try:
        with open(out / "samples.csv", newline="") as f:
            records = list(csv.DictReader(f))
    except OSError:
        return
    suite.prop("results", out)
    betas = sorted({r["beta"] for r in records}, key=float)
    for b in betas:
        rs = [r for r in records if r["beta"] == b]
        counts = {s: sum(1 for r in rs if r.get("status") == s) for s in ("ok", "diverged", "failed")}
        suite.add(Case(f"beta = {float(b):g}", "campaign",
                       output=f"{len(rs)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items())))
    for r in records:
        if r.get("status") != "ok":
            suite.add(Case(f"sample {r['sample']}, beta = {float(r['beta']):g}", "campaign.runs",
                           output=f"run {r.get('status', '?')} (a finding of the campaign; it does not "
                                  f"decide the exit status): {r.get('reason', '')}"))


def cli_main(args: argparse.Namespace) -> int:
    from harness.campaign.engine import Tls
    from harness.campaign.run import Options, run
    from harness.campaign.spec import CampaignError
    from harness.execution.sweep import available_cores

    def log(s: str) -> None:
        sys.stdout.write(s + "\n")
        sys.stdout.flush()

    out = Path(args.out)
    if args.tls_key and not args.tls_cert:
        raise CampaignError("--tls-key needs --tls-cert")
    tls = None
    if args.tls_ca_file or args.tls_cert:
        if not (args.tls_ca_file and args.tls_cert):
            raise CampaignError("TLS needs both --tls-ca-file and --tls-cert")
        tls = Tls(args.tls_ca_file, args.tls_cert, args.tls_key)
    opts = Options(spec=args.spec, out=out, plant=args.plant, controller=args.controller,
                   workers=args.workers or available_cores(), scheduler=args.scheduler, tls=tls, coupling=args.coupling,
                   bound=args.bound, theorem2=args.theorem2, progress=args.progress,
                   analyse=not args.no_analysis, log=log)
    if args.resume and not (out / "campaign.json").is_file():
        log(f"--resume: {out} holds no campaign yet; starting it")
    from harness.output import junit
    rep = junit.active()
    suite = rep.suite(f"campaign {Path(args.spec).name}") if rep is not None else None
    try:
        summary = run(opts)
    finally:
        if suite is not None:
            junit_cases(suite, out)
    log(f"samples: {out / 'samples.csv'}")
    if opts.analyse:
        log(f"report: {out / 'report.md'}")
    bad = sum(r.get("diverged", 0) + r.get("failed", 0) for r in summary.get("per_beta", []))
    if bad:
        log(f"{bad} run(s) diverged or failed (status in samples.csv)")
    return 0
