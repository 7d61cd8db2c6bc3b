"""The benchmark runs and reports its figures (a smoke test: no timing is judged)."""
from __future__ import annotations

import math

from harness.tools import bench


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
