"""The benchmark runs and reports its figures (a smoke test: no timing is judged)."""
from __future__ import annotations

import json
import math
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from harness.system import paths
from harness.tools import bench, bench_baseline, bench_markdown


def test_bench_smoke_reports_ratios_and_both_floors() -> None:
    lines: list[str] = []
    res = bench.run_bench(steps=2000, reps=1, only=["c_loop", "fast"], dostep_calls=2000, log=lines.append,
                          paper_runs=0)
    us = res["us_per_step"]
    assert set(us) == {"c_loop", "fast"}
    assert us["c_loop"]["ratio_to_c_loop"] == 1.0 and us["fast"]["ratio_to_c_loop"] > 0
    comp = res["fmu_compute"]
    # both floors were built from the FMUs' own sources (with -Werror) and measured
    assert "error" not in comp["plant_floor"] and "error" not in comp["controller_floor"], comp
    for key in ("ns_per_plant_dostep", "ns_per_controller_dostep", "plant_dostep_over_floor",
                "controller_dostep_over_floor"):
        assert math.isfinite(comp[key]) and comp[key] > 0
    assert res["end_to_end"] == {}
    assert any("controller floor" in s for s in lines)


def test_the_convergence_study_reports_errors_and_plant_steps_per_tolerance(tmp_path) -> None:  # noqa: ANN001
    """A short horizon (the numbers of the README are from T = 5 s): the tighter tolerance gives
    smaller errors against the monolithic solution, for more plant doSteps."""
    lines: list[str] = []
    res = bench.run_convergence(tmp_path, lines.append, rtols=(1e-2, 1e-4), betas=(10.0,), T=0.02)
    lo, hi = res["cases"]
    assert (lo["rtol"], hi["rtol"]) == (1e-2, 1e-4)
    assert hi["electrical"] < lo["electrical"] and hi["plant_steps"] > lo["plant_steps"]
    assert res["worst_ratio_beta10"] > 1 and any("tolerance proportionality" in s for s in lines)


# ------------------------------------------------------------------------- bench --baseline

ROOT = paths.ROOT
BASELINE_TREE = ("harness", "fmu_src", "modelDescription", "dist", "build/kernel")
# the copy's own harness notes every start (harness/__main__.py is the module -m runs)
MARK = ("import pathlib as _p, sys as _s\n"
        "with open(_p.Path(__file__).with_name('ran.log'), 'a') as _f:\n"
        "    _f.write(' '.join(_s.argv[1:2]) + '\\n')\n")


def copy_of_the_working_tree(dst: Path) -> Path:
    """The built working tree copied (mtimes kept: its kernels stay fresh), outside git, with a
    harness that records each of its runs in harness/ran.log."""
    for d in BASELINE_TREE:
        shutil.copytree(ROOT / d, dst / d, ignore=shutil.ignore_patterns("__pycache__", "objcache"))
    main = dst / "harness" / "__main__.py"
    main.write_text(MARK + main.read_text())
    return dst


def assert_alternated_with_ratio_of_medians(r: dict, target: float) -> None:
    """Both sides ran one after the other, ours first, and the ratio is that of their recorded
    runs' medians (a ratio from one side only fails here)."""
    seq = r["sequence"]
    assert [s["side"] for s in seq] == r["order"] == ["ours", "baseline"] * 2
    for a, b in zip(seq, seq[1:]):
        assert b["started_s"] >= a["started_s"] + a["wall_s"]
    for side in ("ours", "baseline"):
        assert r[side]["runs"] == [s["wall_s"] for s in seq if s["side"] == side]
        assert r[side]["median"] == statistics.median(r[side]["runs"])
    assert r["ratio"] == statistics.median(r["ours"]["runs"]) / statistics.median(r["baseline"]["runs"])
    assert r["target"] == target and r["met"] == (r["ratio"] <= target)


def assert_table_row(row: tuple[str, str, str, str], r: dict) -> None:
    """The table's ratio: the two medians', with the verdict against the target."""
    assert row[3].startswith(f"{r['ours']['median'] / r['baseline']['median']:.3g}x (target <= {r['target']:g}x: ")
    assert row[3].endswith(": met)" if r["met"] else ": NOT met)")


def test_the_baseline_papers_alternate_and_their_ratio_is_that_of_the_recorded_medians(tmp_path: Path) -> None:
    base = copy_of_the_working_tree(tmp_path / "copy")
    lines: list[str] = []
    res = bench_baseline.run_baseline(str(base), ["baseline_paper"], paper_runs=2, log=lines.append)
    assert res["folder"] == str(base.resolve()) and res["revision"] is None   # a folder outside git
    assert res["ours"]["folder"] == str(ROOT) and "campaign" not in res
    # the baseline's runs were the copy's harness (its paper --help, the warm-up, 2 papers), not
    # ours: ours has no ran.log
    assert (base / "harness" / "ran.log").read_text().split() == ["paper"] * 4
    assert not (ROOT / "harness" / "ran.log").exists()
    r = res["paper_newton"]
    assert_alternated_with_ratio_of_medians(r, 0.75)
    assert r["all_pass"] == {"ours": True, "baseline": True}
    assert sum("Newton paper against" in s and "target <= 0.75" in s for s in lines) == 1
    (row,) = bench_markdown.baseline_rows(res)
    assert_table_row(row, r)
    assert bench_markdown.baseline_rows({}) == []


def test_the_baseline_campaigns_alternate_and_each_sides_samples_are_identical_across_reruns(tmp_path: Path) -> None:
    base = copy_of_the_working_tree(tmp_path / "copy")
    lines: list[str] = []
    res = bench_baseline.run_baseline(str(base), ["baseline_campaign"], campaign_runs=2, campaign_samples=1,
                                      campaign_T=0.05, log=lines.append)
    assert "paper_newton" not in res
    assert (base / "harness" / "ran.log").read_text().split() == ["paper", "campaign", "campaign"]
    r = res["campaign"]
    assert_alternated_with_ratio_of_medians(r, 0.5)
    assert r["runs"] == 2 and r["identical_across_reruns"] == {"ours": True, "baseline": True}
    assert len(set(r["samples_sha256"]["ours"] + r["samples_sha256"]["baseline"])) == 1
    assert sum("campaign of 2 runs against" in s and "target <= 0.5" in s for s in lines) == 1
    assert any("byte-identical across reruns: ours yes, baseline yes" in s for s in lines)
    (row,) = bench_markdown.baseline_rows(res)
    assert_table_row(row, r)
    assert "byte-identical across 2 reruns" in row[1] and "byte-identical across 2 reruns" in row[2]


def worktrees() -> str:
    return subprocess.run(["git", "worktree", "list", "--porcelain"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout


def test_a_revision_is_built_in_a_temporary_worktree_removed_also_on_interrupt() -> None:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        with bench_baseline.checkout("HEAD", lines.append) as side:
            tree = side.root
            assert side.revision == head and side.built_here
            assert all((tree / f).is_file() for f in bench_baseline.FMUS)
            assert any((tree / "build" / "kernel").glob("*.so"))
            assert str(tree) in worktrees()
            assert bench_baseline.imported_harness(side) == tree / "harness"
            raise KeyboardInterrupt
    assert any("build_fmus --native-only" in s for s in lines), lines   # this revision knows it
    assert not tree.exists() and not tree.parent.exists() and str(tree) not in worktrees()


@pytest.mark.parametrize("make, why", [
    (lambda p: p, "is no checkout of this project"),
    (lambda p: (p / "harness").mkdir() or (p / "harness" / "__main__.py").write_text("") or p,
     "are not built (no dist/rled_plant.fmu)"),
    (lambda p: "no-such-revision-0123", "neither a folder nor a revision of this repository"),
])
def test_a_bad_baseline_is_one_line_and_exit_2(tmp_path: Path, make, why: str) -> None:  # noqa: ANN001
    before = worktrees()
    r = subprocess.run([sys.executable, "-m", "harness", "bench", "--only", "baseline", "--baseline",
                        str(make(tmp_path)), "-o", str(tmp_path / "bench.json")],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2, r
    assert len(r.stderr.strip().splitlines()) == 1 and why in r.stderr and "--baseline" in r.stderr, r.stderr
    assert not (tmp_path / "bench.json").exists() and worktrees() == before


def test_the_baseline_comparisons_need_a_baseline(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "harness", "bench", "--only", "baseline_paper"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "needs --baseline" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_only_baseline_paper_runs_that_comparison_alone_into_the_json(tmp_path: Path) -> None:
    base = copy_of_the_working_tree(tmp_path / "copy")
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "harness", "bench", "--only", "baseline_paper", "--baseline", str(base),
                        "--paper-runs", "1", "-o", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert set(res) == {"baseline", "machine"}   # no loop, compute or campaign figures
    b = res["baseline"]
    assert "paper_newton" in b and "campaign" not in b and b["paper_newton"]["order"] == ["ours", "baseline"]
    assert (base / "harness" / "ran.log").read_text().split() == ["paper"] * 3
    assert sum("Newton paper against" in s and "target <= 0.75" in s for s in r.stdout.splitlines()) == 1
