"""``python -m harness bench --baseline REV|DIR``: this checkout's end-to-end runs against another
revision's, measured in the same run on the same machine.

The baseline is a folder (a checkout of another revision, its FMUs and kernels built) or a git
revision of this repository: then a detached ``git worktree`` of it is made in a temporary folder,
its native FMUs and kernels are built there by that revision's own build modules run with this
interpreter (``python -m fmu_src.tools.build_fmus [--native-only]``, ``python -m
harness.coupling.kernels``; never its build.sh, which would install into the environment), and the
worktree is removed at the end, also on an error or Ctrl-C.

Both sides run as ``sys.executable -m harness ...`` with cwd = their checkout: Python puts the cwd
first on sys.path, before the editable install's finder, so each side imports its own ``harness``
(checked before anything is timed). After one untimed warm-up paper run of each side, the
comparisons alternate ours / baseline:

  baseline_paper     ``harness paper --coupling newton`` (the bench's end-to-end arguments),
                     --paper-runs times each; target: ours / baseline <= 0.75
  baseline_campaign  ``harness campaign`` of spec.example(--campaign-full) (analysis included), a
                     new OUT each time, --campaign-runs times each; target: ours / baseline <= 0.5,
                     and samples.csv byte-identical across each side's reruns (sha256)

Each reports both sides' median, min and max wall time and the ratio of the medians.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from harness.campaign import spec as spec_mod
from harness.system.paths import ROOT
from harness.tools import end_to_end

COMPARISONS = ("baseline_paper", "baseline_campaign")
ONLY_ALL = "baseline"          # --only baseline: both comparisons
TARGETS = {"baseline_paper": 0.75, "baseline_campaign": 0.5}   # ours / baseline, at most
SIDES = ("ours", "baseline")
FMUS = ("dist/rled_plant.fmu", "dist/oya_controller.fmu")


class BaselineError(Exception):
    """A --baseline that is neither a built checkout nor a revision of this repository (exit 2)."""


@dataclass
class Side:
    """One side of the comparison: the checkout its harness runs from and the environment."""

    name: str
    root: Path
    revision: str | None
    dirty: bool | None
    env: dict[str, str]
    paper_fmi_option: bool = True
    built_here: bool = False

    def describe(self) -> dict[str, Any]:
        return {"folder": str(self.root), "revision": self.revision, "dirty": self.dirty,
                "built_here": self.built_here, "paper_knows_fmi": self.paper_fmi_option}


def _git(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)


def revision_of(folder: Path) -> tuple[str | None, bool | None]:
    """(commit, tracked files modified) of a git checkout; (None, None) for a folder outside git."""
    r = _git(["rev-parse", "HEAD"], folder)
    if r.returncode:
        return None, None
    st = _git(["status", "--porcelain", "--untracked-files=no"], folder)
    return r.stdout.strip(), bool(st.stdout.strip()) if st.returncode == 0 else None


def side_env(own: bool) -> dict[str, str]:
    """The subprocesses' environment. The baseline's drops what would point it at this checkout
    (HARNESS_<KERNEL>_LIB: a kernel library) or keep the cwd off sys.path (PYTHONSAFEPATH)."""
    env = dict(os.environ)
    env.pop("PYTHONSAFEPATH", None)
    if not own:
        for k in [k for k in env if k.startswith("HARNESS_") and k.endswith("_LIB")]:
            del env[k]
    return env


def check_checkout(folder: Path, what: str) -> None:
    if not (folder / "harness" / "__main__.py").is_file():
        raise BaselineError(f"--baseline {what}: {folder} is no checkout of this project (no harness/__main__.py)")
    missing = [f for f in FMUS if not (folder / f).is_file()]
    if missing:
        raise BaselineError(f"--baseline {what}: the FMUs of {folder} are not built (no {missing[0]}): run there "
                            f"python -m fmu_src.tools.build_fmus --native-only && python -m harness.coupling.kernels")


def imported_harness(side: Side) -> Path:
    """Where ``sys.executable`` started in side.root imports ``harness`` from (-c, like -m, puts
    the cwd first on sys.path)."""
    r = subprocess.run([sys.executable, "-c", "import harness; print(harness.__file__)"], cwd=side.root,
                       capture_output=True, text=True, env=side.env)
    if r.returncode:
        raise RuntimeError(f"{side.name}: python cannot import harness in {side.root}: {end_to_end.last_line(r)}")
    return Path(r.stdout.strip()).resolve().parent


def knows_option(root: Path, env: dict[str, str], module_args: list[str], option: str) -> bool:
    """Whether ``python -m MODULE ... --help`` in root lists option (an older revision may not)."""
    r = subprocess.run([sys.executable, "-m", *module_args, "--help"], cwd=root, capture_output=True, text=True,
                       env=env)
    return r.returncode == 0 and option in r.stdout


def build(root: Path, env: dict[str, str], log: Callable[[str], None]) -> None:
    """The revision's native FMUs and kernels, by its own build modules (never its build.sh)."""
    cmds = [[sys.executable, "-m", "fmu_src.tools.build_fmus"]]
    if knows_option(root, env, ["fmu_src.tools.build_fmus"], "--native-only"):
        cmds[0].append("--native-only")
    if (root / "harness" / "coupling" / "kernels" / "__main__.py").is_file():
        cmds.append([sys.executable, "-m", "harness.coupling.kernels"])
    # then the sources byte-compiled, as this checkout's are: not inside the first timed run
    cmds.append([sys.executable, "-m", "compileall", "-q", "harness", "fmu_src"])
    for cmd in cmds:
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env=env)
        if r.returncode:
            raise RuntimeError(f"the baseline does not build: {' '.join(cmd[1:])} exited {r.returncode}: "
                               f"{end_to_end.last_line(r)}")
        log(f"  baseline: {' '.join(cmd[1:])} ({time.perf_counter() - t0:.1f} s)")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt meanwhile, so the temporary worktree is removed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def checkout(baseline: str, log: Callable[[str], None] = print) -> Iterator[Side]:
    """The baseline side: the folder baseline, or a built temporary worktree of the revision
    baseline (removed on leaving, whatever happens)."""
    folder = Path(baseline).expanduser()
    if folder.is_dir():
        folder = folder.resolve()
        check_checkout(folder, baseline)
        if not any((folder / "build" / "kernel").glob("*.so")):
            log(f"  baseline: no kernel in {folder / 'build' / 'kernel'}: the warm-up run builds them")
        rev, dirty = revision_of(folder)
        yield Side("baseline", folder, rev, dirty, side_env(False))
        return
    if baseline.startswith("-") or not baseline.strip():
        raise BaselineError(f"--baseline {baseline!r}: neither a folder nor a revision")
    r = _git(["rev-parse", "--verify", "--quiet", "--end-of-options", f"{baseline}^{{commit}}"], ROOT)
    if r.returncode:
        where = "a revision of this repository" if _git(["rev-parse", "--git-dir"], ROOT).returncode == 0 \
            else f"a revision ({ROOT} is no git repository)"
        raise BaselineError(f"--baseline {baseline}: neither a folder nor {where}")
    rev = r.stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="harness-baseline-"))
    tree = tmp / f"rev-{rev[:12]}"
    try:
        with sigterm_as_interrupt():
            w = _git(["worktree", "add", "--detach", str(tree), rev], ROOT)
            if w.returncode:
                raise RuntimeError(f"git worktree add {rev[:12]} failed: {end_to_end.last_line(w)}")
            log(f"  baseline: revision {baseline} = {rev[:12]}, checked out in {tree}")
            side = Side("baseline", tree, rev, False, side_env(False), built_here=True)
            build(tree, side.env, log)
            check_checkout(tree, baseline)
            yield side
    finally:
        if tree.exists():
            if _git(["worktree", "remove", "--force", str(tree)], ROOT).returncode:
                shutil.rmtree(tree, ignore_errors=True)
        _git(["worktree", "prune"], ROOT)
        shutil.rmtree(tmp, ignore_errors=True)


def ours() -> Side:
    rev, dirty = revision_of(ROOT)
    return Side("ours", ROOT, rev, dirty, side_env(True))


def stats(xs: list[float]) -> dict[str, Any]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "runs": xs}


def interleaved(runs: int, run: Callable[[Side, int], dict[str, Any]], sides: tuple[Side, Side],
                log: Callable[[str], None], label: str) -> list[dict[str, Any]]:
    """runs rounds of ours then baseline; every run's side, start (s from the first) and result."""
    seq: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for i in range(runs):
        for side in sides:
            start = time.perf_counter() - t0
            got = run(side, i)
            seq.append({"side": side.name, "round": i, "started_s": start, **got})
            log(f"  {label} {i + 1}/{runs}, {side.name}: {got['wall_s']:.2f} s")
    return seq


def summarise(seq: list[dict[str, Any]], key: str) -> dict[str, Any]:
    """Both sides' statistics from the recorded runs, the ratio of the medians and the target."""
    by = {s: stats([r["wall_s"] for r in seq if r["side"] == s]) for s in SIDES}
    ratio = by["ours"]["median"] / by["baseline"]["median"]
    return {"order": [r["side"] for r in seq], "sequence": seq, "ours": by["ours"], "baseline": by["baseline"],
            "ratio": ratio, "target": TARGETS[key], "met": ratio <= TARGETS[key]}


def identical(shas: list[str]) -> bool | None:
    """Whether every rerun gave the same samples.csv (None: a single run, nothing to compare)."""
    return len(set(shas)) == 1 if len(shas) > 1 else None


def _yes(x: bool | None) -> str:
    return "one run only" if x is None else ("yes" if x else "NO")


def compare_paper(sides: tuple[Side, Side], runs: int, work: Path, fmi: int,
                  log: Callable[[str], None]) -> dict[str, Any]:
    def run(side: Side, i: int) -> dict[str, Any]:
        return end_to_end.run_paper("newton", work / f"paper_{side.name}_{i}", fmi if side.paper_fmi_option else None,
                                    side.root, side.env)
    for side in sides:   # warm-up, not timed: page cache, byte code, a kernel built on first use
        run(side, -1)
    res = summarise(interleaved(runs, run, sides, log, "Newton paper"), "baseline_paper")
    res["commands"] = {s.name: end_to_end.paper_command("newton", Path("OUT"), fmi if s.paper_fmi_option else None)[1:]
                       for s in sides}
    res["all_pass"] = {s: all(r["all_pass"] for r in res["sequence"] if r["side"] == s) for s in SIDES}
    return res


def compare_campaign(sides: tuple[Side, Side], runs: int, samples: int, T: float | None, work: Path,
                     log: Callable[[str], None]) -> dict[str, Any]:
    spec = work / "campaign_spec.toml"
    spec.write_text(spec_mod.example(samples, T))

    def run(side: Side, i: int) -> dict[str, Any]:
        out = work / f"campaign_{side.name}_{i}"
        try:
            return end_to_end.run_campaign(spec, out, side.root, side.env)
        finally:
            shutil.rmtree(out, ignore_errors=True)
    res = summarise(interleaved(runs, run, sides, log, f"campaign of {2 * samples:,} runs"), "baseline_campaign")
    shas = {s: [r["samples_sha256"] for r in res["sequence"] if r["side"] == s] for s in SIDES}
    res.update({"samples": samples, "runs": 2 * samples, "T": T, "spec": spec.read_text(),
                "samples_sha256": shas, "identical_across_reruns": {s: identical(shas[s]) for s in SIDES},
                "identical_to_baseline": set(shas["ours"]) == set(shas["baseline"])})
    return res


def verdict_line(label: str, rev: str, r: dict[str, Any]) -> str:
    o, b = r["ours"], r["baseline"]
    return (f"  {label} against {rev}: ours {o['median']:.3g} s (min {o['min']:.3g}, max {o['max']:.3g}), "
            f"baseline {b['median']:.3g} s (min {b['min']:.3g}, max {b['max']:.3g}); ratio of medians "
            f"{r['ratio']:.3f}, target <= {r['target']:g}: {'met' if r['met'] else 'NOT met'}")


def label_of(argument: str, side: Side) -> str:
    """How the printout names the baseline: its commit (with the name given, e.g. HEAD), or its folder."""
    if side.revision is None:
        return str(side.root)
    short = side.revision[:12]
    return short if side.revision.startswith(argument) else f"{argument} ({short})"


def run_baseline(baseline: str, only: list[str] | None, paper_runs: int = 3, campaign_runs: int = 2,
                 campaign_samples: int = 1000, campaign_T: float | None = None, fmi: int = 2,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
    """The selected comparisons (only: names of COMPARISONS or ONLY_ALL; None: all) against
    baseline; raises BaselineError for a bad baseline before anything runs."""
    wanted = [c for c in COMPARISONS if only is None or c in only or ONLY_ALL in only]
    if paper_runs <= 0 and "baseline_paper" in wanted:
        wanted.remove("baseline_paper")
    if (campaign_runs <= 0 or campaign_samples <= 0) and "baseline_campaign" in wanted:
        wanted.remove("baseline_campaign")
    if not wanted:
        raise BaselineError(f"--baseline {baseline}: nothing to compare (--paper-runs, --campaign-runs or "
                            "--campaign-full is 0)")
    me = ours()
    out: dict[str, Any] = {"argument": baseline, "python": sys.executable, "ours": me.describe()}
    work = Path(tempfile.mkdtemp(prefix="harness-bench-baseline-"))
    try:
        with sigterm_as_interrupt(), checkout(baseline, log) as base:
            label = label_of(baseline, base)
            sides = (me, base)
            for side in sides:
                got = imported_harness(side)
                if got != (side.root / "harness").resolve():
                    raise RuntimeError(f"{side.name}: python in {side.root} imports harness from {got}, "
                                       f"not from that checkout")
            base.paper_fmi_option = knows_option(base.root, base.env, ["harness", "paper"], "--fmi")
            if not base.paper_fmi_option and fmi != 2:
                raise BaselineError(f"--baseline {baseline}: its harness paper has no --fmi (FMI 2.0 only)")
            out.update({"revision": base.revision, "folder": str(base.root), "label": label,
                        "baseline": base.describe()})
            log("")
            log(f"  against the baseline {label} in {base.root}, alternating ours / baseline, "
                f"the same interpreter {sys.executable}")
            if "baseline_paper" in wanted:
                try:
                    r = compare_paper(sides, paper_runs, work, fmi, log)
                    out["paper_newton"] = r
                    log(verdict_line("Newton paper", label, r))
                except RuntimeError as exc:
                    out["paper_newton"] = {"error": str(exc)}
                    log(f"  Newton paper against {label} failed: {exc}")
            if "baseline_campaign" in wanted:
                try:
                    r = compare_campaign(sides, campaign_runs, campaign_samples, campaign_T, work, log)
                    out["campaign"] = r
                    log(verdict_line(f"campaign of {r['runs']:,} runs", label, r))
                    same = r["identical_across_reruns"]
                    log(f"  samples.csv byte-identical across reruns: ours {_yes(same['ours'])}, baseline "
                        f"{_yes(same['baseline'])}; ours the same as the baseline's: "
                        f"{'yes' if r['identical_to_baseline'] else 'no'}")
                except RuntimeError as exc:
                    out["campaign"] = {"error": str(exc)}
                    log(f"  campaign against {label} failed: {exc}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out
