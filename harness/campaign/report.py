"""A campaign's figures (SVG, harness/output/svg.py) and report.md.

- ``histograms.svg``: each metric's distribution over the runs, one step outline (colour and
  dash pattern) per beta.
- ``metrics_vs_parameters.svg``: each metric against each sampled quantity (rows: metrics,
  columns: parameters), one colour and hollow marker shape per beta.
- ``worst_runs.svg``: the worst runs (and the worst case found) re-run: ||q_tilde||(t), |u_P|, |I_P|
  on a log time axis, the values at t = 0 on its left edge.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from harness.campaign.spec import METRICS, Spec
from harness.output.report import md_table
from harness.output.results import atomic_write_text, remove_files
from harness.output.plots import T0_LABEL
from harness.output.svg import DASH_NAMES, MARKERS, Figure
from harness.system.layout import COLUMNS

LABELS = {"max_q_tilde_deg": "max ||q_tilde|| [deg]", "q_tilde_T_deg": "||q_tilde(T)|| [deg]",
          "peak_u_P_V": "peak |u_P| [V]", "peak_I_P_A": "peak |I_P| [A]"}
OBJECTIVE = {"q_tilde_T_deg": "||q_tilde(T)|| (`q_tilde_T_deg`, the error at the horizon: the initial error "
                              "excluded, the spec's default)",
             "max_q_tilde_deg": "max ||q_tilde|| (`max_q_tilde_deg`: with an initial error this is "
                                "||q_tilde(0)||, so the search finds the largest initial error)",
             "peak_u_P_V": "peak |u_P| (`peak_u_P_V`)", "peak_I_P_A": "peak |I_P| (`peak_I_P_A`)"}
LOG = {"peak_u_P_V", "peak_I_P_A", "q_tilde_T_deg"}
FIGURES = ("histograms", "metrics_vs_parameters", "worst_runs")


def _save(fig: Figure, path: Path) -> None:
    atomic_write_text(path, fig.svg())


def remove_figures(out: Path) -> None:
    """Delete the figures of an earlier analysis (and the PNGs of the versions that drew with
    matplotlib) before they are drawn again."""
    remove_files(out / (stem + suffix) for stem in FIGURES for suffix in (".svg", ".png"))


def _ok(records: list[dict[str, Any]], beta: float, key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in records if r["beta"] == beta and r.get("status") == "ok"
                     and isinstance(r.get(key), (int, float))])


def histograms(out: Path, spec: Spec, records: list[dict[str, Any]]) -> str:
    fig = Figure(10, 6.5)
    axes = fig.subplots(2, 2, left=0.9, right=0.2, bottom=0.6, top=0.5, hspace=0.35, wspace=0.3).ravel()
    for a, m in zip(axes, METRICS):
        for beta in spec.betas:
            v = _ok(records, beta, m)
            if not v.size:
                continue
            if m in LOG and np.all(v > 0):
                bins = np.logspace(math.log10(v.min()), math.log10(v.max()) + 1e-12, 30)
                a.set_xscale("log")
            else:
                bins = 30
            ln = a.hist(v, bins=bins)   # a step outline, one dash pattern per beta: overlaps stay readable
            ln.label = f"beta = {beta:g} ({DASH_NAMES[ln.dash]} outline)"
        a.xlabel = LABELS[m]
        a.ylabel = "runs"
        a.legend(fontsize=8)
    fig.suptitle(f"{spec.samples} samples x {len(spec.betas)} betas: distribution of each metric\n"
                 "(each beta's histogram is a step outline of its own dash pattern)")
    _save(fig, out / "histograms.svg")
    return "histograms.svg"


def scatter(out: Path, spec: Spec, records: list[dict[str, Any]]) -> str | None:
    cols = spec.columns
    if not cols:
        return None
    fig = Figure(2.6 * len(cols) + 1, 2.3 * len(METRICS) + 0.6)
    axes = fig.subplots(len(METRICS), len(cols), left=0.9, right=0.2, bottom=0.6, top=0.5, hspace=0.35, wspace=0.3)
    for i, m in enumerate(METRICS):
        for j, col in enumerate(cols):
            a = axes[i, j]
            a.label_pt = 8.0
            for beta in spec.betas:   # hollow markers, one shape per beta
                rs = [r for r in records if r["beta"] == beta and r.get("status") == "ok"]
                pts = a.scatter([r[col] for r in rs], [r[m] for r in rs])
                pts.label = f"beta = {beta:g} ({MARKERS[pts.marker]}s)"
            if m in LOG:
                a.set_yscale("log")
            if i == len(METRICS) - 1:
                a.xlabel = col
            if j == 0:
                a.ylabel = LABELS[m]
            if i == 0 and j == 0:
                a.legend(fontsize=7)
    fig.suptitle("each metric against each sampled quantity")
    _save(fig, out / "metrics_vs_parameters.svg")
    return "metrics_vs_parameters.svg"


def worst_figure(out: Path, worst: list[dict[str, Any]], metric: str) -> str | None:
    runs = [w for w in worst if "rows" in w]
    if not runs:
        return None
    col = {c: i for i, c in enumerate(COLUMNS)}
    fig = Figure(11, 8)
    axes = fig.subplots(3, 1, left=0.9, right=0.2, bottom=0.6, top=0.5, hspace=0.35, sharex=True)[:, 0]
    for w in runs:   # (t = 0 included: the log time axis draws it on its left edge)
        r = np.asarray(w["rows"])
        t = r[:, col["t"]]
        axes[0].plot(t, np.degrees(r[:, col["q_tilde_norm"]]), label=w["label"])
        axes[1].plot(t, np.max(np.abs(r[:, [col["u_P[1]"], col["u_P[2]"]]]), axis=1))
        axes[2].plot(t, np.max(np.abs(r[:, [col["I_P[1]"], col["I_P[2]"]]]), axis=1))
    axes[0].ylabel = "||q_tilde|| [deg]"
    axes[1].ylabel = "max_i |u_P,i| [V]"
    axes[2].ylabel = "max_i |I_P,i| [A]"
    for a in axes:
        a.set_xscale("log")
        a.edge_label = T0_LABEL
    axes[1].set_yscale("log")
    axes[2].set_yscale("log")
    axes[2].xlabel = "t [s] (log)"
    axes[0].legend(fontsize=7)
    fig.suptitle(f"the worst runs by {LABELS[metric].rsplit(' [', 1)[0]} (and the worst case found), re-run")
    _save(fig, out / "worst_runs.svg")
    return "worst_runs.svg"


def stats(spec: Spec, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for beta in spec.betas:
        rs = [r for r in records if r["beta"] == beta]
        row: dict[str, Any] = {"beta": beta, "runs": len(rs)}
        for s in ("ok", "diverged", "failed"):
            row[s] = sum(1 for r in rs if r.get("status") == s)
        for m in METRICS:
            v = _ok(records, beta, m)
            row[m] = {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())} if v.size else None
        if any("bound_ok" in r for r in rs):
            row["bound_ok"] = sum(1 for r in rs if r.get("bound_ok") is True)
        if any("thm2_default" in r for r in rs):
            row["thm2_default"] = sum(1 for r in rs if r.get("thm2_default") is True)
        rows.append(row)
    return rows


def _g(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def stats_rows(st: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The main table: runs and each metric's min / median / max per beta (md_table escapes the
    pipes of ||q_tilde|| and |u_P|)."""
    rows = []
    for r in st:
        row = {k: r[k] for k in ("beta", "runs", "ok", "diverged", "failed")}
        for m in METRICS:
            row[f"{LABELS[m]} min / median / max"] = (" / ".join(_g(r[m][k]) for k in ("min", "median", "max"))
                                                      if r[m] else "-")
        rows.append(row)
    return rows


def worst_rows(worst: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for w in worst:
        thm = ("holds" if w.get("thm2_default") else f"fails: {w.get('thm2_failing', '')}") if "thm2_default" in w else "-"
        rows.append({"run": w["label"], "status": f"{w['status']} {w.get('reason', '')}".strip(),
                     **{LABELS[m]: _g(w.get(m, "-")) for m in METRICS},
                     "delta of (40)": _g(w.get("delta", "-")), "Theorem 2 (default reading)": thm})
    return rows


def write(out: Path, spec: Spec, records: list[dict[str, Any]], worst: list[dict[str, Any]],
          wc: dict[str, Any] | None) -> dict[str, Any]:
    """The figures, report.md; the summary's analysis fields."""
    remove_figures(out)
    figs = [f for f in (histograms(out, spec, records), scatter(out, spec, records),
                        worst_figure(out, worst, spec.worst_case["metric"])) if f]
    st = stats(spec, records)
    lines = [f"# Robustness campaign {spec.digest()[:12]}", "",
             f"{spec.samples} samples ({spec.method}, seed {spec.seed}) x betas "
             f"{', '.join(f'{b:g}' for b in spec.betas)}, {spec.coupling} coupling, "
             f"T = {spec.base['T']:g} s, base scenario `{spec.raw['base']}`.", "",
             "Sampled: " + (", ".join(f"`{d.column}` in [{d.lo:.6g}, {d.hi:.6g}]" for d in spec.dims) or "nothing"), "",
             md_table(stats_rows(st)), "",
             "max ||q_tilde|| is over the whole run, t = 0 included: with an initial error it is "
             "||q_tilde(0)||, the same at every beta; ||q_tilde(T)|| is the error at the horizon.", "",
             f"## The worst runs (re-run), by {LABELS[spec.worst_case['metric']]}", "",
             md_table(worst_rows(worst)), ""]
    if wc and wc.get("best"):
        b = wc["best"]
        lines += ["", "## Worst case found", "",
                  f"Nelder-Mead from the {len(wc['searches'])} worst sample(s), maximising "
                  f"{OBJECTIVE.get(wc['metric'], '`' + wc['metric'] + '`')}: "
                  f"{_g(b['value'])} at beta = {b['beta']:g} (the start had {_g(b['start_value'])}, "
                  f"{b['evaluations']} co-simulations):", ""]
        lines += [f"- `{c}` = {v!r}" for c, v in zip(spec.columns, b["values"])]
    lines += [""] + [f"![{f}]({f})" for f in figs] + [""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return {"per_beta": st, "worst_runs": [{k: v for k, v in w.items() if k != "rows"} for w in worst],
            "worst_case": wc.get("best") if wc else None, "figures": figs}
