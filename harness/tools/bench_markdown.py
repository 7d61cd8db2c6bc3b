"""The bench's results (the JSON that ``python -m harness bench`` writes) as one Markdown table:
each figure beside the baseline it is measured against in the same run, and the ratio.

``python -m harness bench --markdown`` prints it after a run; ``--markdown --from FILE`` renders an
earlier run's JSON without running anything (the README's table is that output for
docs/bench.json).
"""
from __future__ import annotations

import math
from typing import Any

LOOP_NAMES = {
    "fast": "our master (explicit Gauss-Seidel, compiled loop, recording and checks), per step",
    "python": "our pure Python reference loop, per step",
    "fmpy_naive": "a naive fmpy FMU2Slave loop, per step",
    "libcosim": "libcosim (libcosimpy, its fixed-step Jacobi-like master), per step",
    "container": "an `fmucontainer -sequential` container FMU through fmpy, per step",
}


def _us(x: float) -> str:
    return f"{x:.3g} us"


def _s(r: dict[str, Any]) -> str:
    return f"{r['median']:.3g} s ({r['min']:.3g}-{r['max']:.3g})"


def _ratio(a: float | None, b: float | None) -> str:
    if a is None or b is None or not b or math.isnan(a) or math.isnan(b):
        return "-"
    return f"{a / b:.3g}x"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3g} %"


def table_rows(res: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(what is measured, result, baseline of the same run, ratio) for every part the run has."""
    rows: list[tuple[str, str, str, str]] = []
    loops = res.get("us_per_step", {})
    c = loops.get("c_loop", {}).get("median")
    setup = res.get("setup", {})
    base_c = f"plain C loop calling the FMUs: {_us(c)}" if c else "-"
    for name, label in LOOP_NAMES.items():
        if name in loops:
            rows.append((label, _us(loops[name]["median"]), base_c, _ratio(loops[name]["median"], c)))
    comp = res.get("fmu_compute", {})
    fmi = setup.get("fmi", 2)
    plant_floor = comp.get("plant_floor", {}).get("ns_per_rk4_substep")
    if "ns_per_plant_dostep" in comp:
        rows.append((f"plant fmi{fmi}DoStep at h = 1 us", f"{comp['ns_per_plant_dostep']:.3g} ns",
                     f"its one RK4 sub-step alone: {plant_floor:.3g} ns" if plant_floor else "-",
                     _ratio(comp["ns_per_plant_dostep"], plant_floor)))
    ctrl_floor = comp.get("controller_floor", {}).get("ns_per_step")
    if "ns_per_controller_dostep" in comp:
        rows.append((f"controller fmi{fmi}DoStep at h = 1 us", f"{comp['ns_per_controller_dostep']:.3g} ns",
                     f"its arithmetic alone: {ctrl_floor:.3g} ns" if ctrl_floor else "-",
                     _ratio(comp["ns_per_controller_dostep"], ctrl_floor)))
    versions = comp.get("controller_fmi3_over_fmi2", {})
    if "ratio" in versions:
        rows.append(("controller fmi3DoStep at h = 1 us (FMI 3.0)", f"{versions['ns_fmi3']:.3g} ns",
                     f"its fmi2DoStep (FMI 2.0), alternating: {versions['ns_fmi2']:.3g} ns", f"{versions['ratio']:.3g}x"))
    e2e = res.get("end_to_end", {})
    ex, nw = e2e.get("paper_explicit", {}), e2e.get("paper_newton", {})
    for key, label in (("paper_explicit", "`harness paper`, explicit Gauss-Seidel"),
                       ("paper_newton", "`harness paper --coupling newton`")):
        r = e2e.get(key, {})
        if "median" not in r:
            continue
        checks = "checks pass" if r.get("all_pass") else "a check FAILS"
        result = (f"{_s(r)} wall; {r['plant_steps']:,} plant doSteps; {checks}; "
                  f"{_pct(r.get('max_mono_relative'))} of max ||q_tilde|| from the monolithic solution")
        if key == "paper_newton" and "median" in ex:
            rows.append((label, result, f"the explicit paper: {ex['median']:.3g} s, {ex['plant_steps']:,} plant doSteps",
                         _ratio(r["median"], ex["median"])))
        else:
            rows.append((label, result, "-", "-"))
    conv = res.get("newton_convergence", {})
    if conv.get("cases"):
        lo, hi = min(conv["rtols"]), max(conv["rtols"])
        for key in sorted(k for k in conv if k.startswith("worst_ratio_beta")):
            beta = key.removeprefix("worst_ratio_beta")
            rs = [x for x in conv["cases"] if f"{x['beta']:g}" == beta]
            worst = {x["rtol"]: max(x["q_tilde"], x["electrical"]) for x in rs}
            rows.append((f"Newton error control, case zero, beta = {beta}: worst error at rtol {lo:g}",
                         _pct(worst.get(lo)), f"at rtol {hi:g}: {_pct(worst.get(hi))}",
                         f"{1 / conv[key]:.3g}x" if conv[key] else "-"))
    camp = res.get("campaign", {})
    if "dask_2_s" in camp:
        rows.append((f"campaign engine, {camp['runs']} runs on a local Dask cluster of 2 workers",
                     f"{camp['dask_2_s']:.3g} s", f"1 worker: {camp['dask_1_s']:.3g} s",
                     _ratio(camp["dask_2_s"], camp["dask_1_s"])))
        rows.append(("the same runs on Dask, 2 workers", f"{camp['dask_2_s']:.3g} s",
                     f"the forked sweep, 2 jobs: {camp['sweep_2_s']:.3g} s",
                     _ratio(camp["dask_2_s"], camp["sweep_2_s"])))
    full = camp.get("full", {})
    if "wall_s" in full:
        rows.append((f"a campaign of {full['runs']:,} runs (analysis and report included)",
                     f"{full['wall_s']:.3g} s", "-", "-"))
    rows += baseline_rows(res.get("baseline", {}))
    return rows


def _reruns(same: bool | None, n: int) -> str:
    if same is None:
        return "samples.csv of one run"
    return f"samples.csv {'byte-identical' if same else 'NOT identical'} across {n} reruns"


def baseline_rows(b: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """The comparisons with another revision (bench --baseline), ratios of the recorded medians."""
    rows: list[tuple[str, str, str, str]] = []
    rev = b.get("label") or (b.get("revision") or "?")[:12]
    for key, label in (("paper_newton", f"`harness paper --coupling newton` against {rev}"),
                       ("campaign", f"a campaign of {b.get('campaign', {}).get('runs', 0):,} runs against {rev} "
                                    "(analysis and report included)")):
        r = b.get(key, {})
        if "ours" not in r:
            continue
        o, base = r["ours"], r["baseline"]
        result, against = f"{_s(o)} wall", f"{rev}: {_s(base)} wall"
        if key == "campaign":
            same = r.get("identical_across_reruns", {})
            result += "; " + _reruns(same.get("ours"), len(o["runs"]))
            against += "; " + _reruns(same.get("baseline"), len(base["runs"]))
        verdict = "met" if o["median"] / base["median"] <= r["target"] else "NOT met"
        rows.append((label, result, against, f"{_ratio(o['median'], base['median'])} (target <= {r['target']:g}x: "
                                             f"{verdict})"))
    return rows


def escape(cell: str) -> str:
    """A Markdown table cell: pipes escaped."""
    return cell.replace("|", "\\|")


def render(res: dict[str, Any]) -> str:
    """The table and one line naming the machine and the run's setup."""
    lines = ["| what is measured | result | baseline, measured in the same run | ratio |",
             "| --- | --- | --- | --- |"]
    lines += ["| " + " | ".join(escape(c) for c in row) + " |" for row in table_rows(res)]
    m, s = res.get("machine", {}), res.get("setup", {})
    where = (f"Measured by `harness bench` on {m.get('platform', '?')} ({m.get('cpus', '?')} cores, "
             f"Python {m.get('python', '?')})")
    if "h" in s:
        where += (f"; the loops: the paper's caption case at beta = {s['beta']:g}, h = {s['h'] * 1e9:.0f} ns, "
                  f"{s['steps']:,} steps, median of {s['repetitions']} repetitions")
    return "\n".join(lines) + "\n\n" + where + ".\n"
