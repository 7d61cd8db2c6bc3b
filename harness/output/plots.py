"""The figures of a results folder (SVG, harness/output/svg.py), analogues of the paper's.

- ``fig3_trajectory.svg``: the desired trajectory q_d(t), q_d_dot(t) (Fig. 3).
- ``q_tilde_<case>.svg``: q_tilde_1 and q_tilde_2 in deg against t, one line per beta; for the
  case q_tilde(0) = [5, -5] deg this is Fig. 4, for q_tilde(0) = 0 Fig. 5.
- ``bound_<case>.svg``: ||q_tilde||^2 against the bound (40) for each beta, when the checks
  carry the bound curve (``Check.curves['bound']``); skipped otherwise.
- ``inputs_<case>.svg``: u_P and I_P against t on a log time axis, symmetric-log values (the
  initial transient, microseconds long, is orders of magnitude above the tracking phase); the
  values at t = 0 (5e7 V at beta = 10) as markers on the axis' left edge.
- ``drive_<case>.svg``: on a drive, commanded against applied voltage and the true against the
  measured tracking error (harness/output/drive.py).

Each file is written atomically. ``make_plots`` returns the list of Plot entries for the report;
``parts`` selects some of the four kinds (PARTS), so that a caller can draw the ones that need no
check results while the checks run (harness/cli.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.output import drive
from harness.output.results import Case, Results, atomic_write_text, remove_files
from harness.output.svg import GENERATOR, Figure

DEG = 180.0 / math.pi
PARTS = ("trajectory", "q_tilde", "bound", "inputs", "drive")  # in the report's order
T0_LABEL = "t = 0 (on the left edge)"   # the legend entry of the t = 0 samples on a log time axis


@dataclass
class Plot:
    file: str
    title: str
    caption: str
    part: str = ""


def in_report_order(plots: list[Plot]) -> list[Plot]:
    return sorted(plots, key=lambda p: PARTS.index(p.part) if p.part in PARTS else len(PARTS))


# the figure files this module writes (and, as PNG, the versions that drew with matplotlib)
FIGURE_FILES = ("fig3_trajectory", "q_tilde_*", "bound_*", "inputs_*", "drive_*")


def remove_figures(out: str | Path, results: Results | None = None) -> None:
    """Delete a folder's figures before they are drawn again, so that a figure that is no longer
    drawn (a case no longer there, an old format) cannot sit next to the new report: the SVGs of
    those names that this harness wrote (svg.GENERATOR in them), and, for the folder's cases, the
    files of exactly the names it draws, as SVG or PNG. A user's other files stay."""
    out = Path(out)
    ours = [out / f for f in _figure_names(results)] if results is not None else []
    for stem in FIGURE_FILES:
        for p in out.glob(stem + ".svg"):
            try:
                with open(p, "rb") as fh:
                    if GENERATOR.encode() in fh.read(400):
                        ours.append(p)
            except OSError:
                pass
    remove_files(ours)


def _figure_names(results: Results) -> list[str]:
    stems = ["fig3_trajectory"] + [f"{kind}_{g}" for g in results.groups() for kind in ("q_tilde", "bound", "inputs")]
    stems += [f"drive_{c.name}" for c in drive.on_drive(results)]
    return [s + suffix for s in stems for suffix in (".svg", ".png")]


def _save(fig: Figure, path: Path) -> None:
    # no fsync (about 2 ms a figure): a figure is drawn from the results folder, again by
    # `harness report` should a crash of the machine cut it
    atomic_write_text(path, fig.svg(), durable=False)


def _fig_label(q_tilde0_deg: list[float]) -> str:
    v = [round(float(x), 9) for x in q_tilde0_deg]
    if v == [5.0, -5.0]:
        return "analogue of Fig. 4"
    if v == [0.0, 0.0]:
        return "analogue of Fig. 5"
    return "as Fig. 4, other initial error"


def _qt0(c: Case) -> str:
    return "[" + ", ".join(f"{x:g}" for x in c.q_tilde0_deg) + "] deg"


def bound_curves(results: Results, checks: list | None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{case name: (t, bound of ||q_tilde||^2)}: the curves the bound check carries
    (``Check.curves["bound"]``, one array over each case's recorded times)."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for ch in checks or []:
        curves = getattr(ch, "curves", None) or {}
        for name, arr in (curves.get("bound") or {}).items():
            try:
                c = results.case(name)
            except KeyError:
                continue
            out[name] = (np.asarray(c.data["t"]), np.asarray(arr, dtype=float))
    return out


def make_plots(results: Results, out_dir: str | Path | None = None,
               checks: list | None = None, parts: tuple[str, ...] = PARTS) -> list[Plot]:
    out = Path(out_dir) if out_dir is not None else results.path
    plots: list[Plot] = []
    if not results.cases:
        return plots
    for part in parts:
        plots.extend(_DRAW[part](results, out, checks))
    return in_report_order(plots)


def _trajectory(results: Results, out: Path, checks: list | None) -> list[Plot]:
    T = max(c.T for c in results.cases)

    # Fig. 3: the desired trajectory
    c0 = results.cases[0]
    try:
        ref = c0.reference()
        t = np.linspace(0.0, T, 2001)
        qd, qdd = ref.evaluate(t)
    except Exception:  # noqa: BLE001 (fall back on the recorded samples)
        t = c0.data["t"]
        qd = np.column_stack([c0.data["q_d[1]"], c0.data["q_d[2]"]])
        qdd = np.column_stack([c0.data["q_d_dot[1]"], c0.data["q_d_dot[2]"]])
    fig = Figure(7, 5)
    ax1, ax2 = fig.subplots(2, 1, top=0.65, sharex=True)[:, 0]
    for i in range(2):
        ax1.plot(t, qd[:, i] * DEG, label=f"q_d{i + 1}")
        ax2.plot(t, qdd[:, i] * DEG, label=f"q_d_dot{i + 1}")
    ax1.ylabel = "q_d [deg]"
    ax2.ylabel = "q_d_dot [deg/s]"
    ax2.xlabel = "t [s]"
    for a in (ax1, ax2):
        a.legend()
    desc = c0.trajectory
    if desc.get("type") == "exponential":
        sub = (f"q_f + (q_d(0) - q_f)(1 + a t) e^(-a t), q_d(0) = {np.round(desc['q_d0_deg'], 6).tolist()} deg, "
               f"q_f = {np.round(desc['q_f_deg'], 6).tolist()} deg, a = {desc['a']:g} 1/s")
    else:
        sub = f"from {desc.get('file', 'a CSV file')}"
    fig.suptitle("Desired trajectory (analogue of Fig. 3)\n" + sub, fontsize=9)
    _save(fig, out / "fig3_trajectory.svg")
    return [Plot("fig3_trajectory.svg", "Desired trajectory (analogue of Fig. 3, whose trajectory the paper does not give)", sub,
                 "trajectory")]


def _q_tilde(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """Figs. 4 and 5: q_tilde per beta."""
    plots = []
    for g, cases in results.groups().items():
        fig = Figure(7, 5.5)
        axs = fig.subplots(2, 1, sharex=True)[:, 0]
        for i, a in enumerate(axs):
            a.ylabel = f"q_tilde{i + 1} [deg]"
        axs[1].xlabel = "t [s]"
        for c in cases:
            d = c.data
            for i, a in enumerate(axs):
                a.plot(d["t"], (d[f"q[{i + 1}]"] - d[f"q_d[{i + 1}]"]) * DEG, label=f"beta = {c.beta:g}")
        axs[0].legend()  # one legend: the same lines in both axes
        lab = _fig_label(cases[0].q_tilde0_deg)
        fig.suptitle(f"Tracking error, case {g}: q_tilde(0) = {_qt0(cases[0])} ({lab})")
        f = f"q_tilde_{g}.svg"
        _save(fig, out / f)
        plots.append(Plot(f, f"Tracking error, case {g} ({lab})", f"q_tilde_1 (top) and q_tilde_2 for each beta, "
                                                                    f"q_tilde(0) = {_qt0(cases[0])}", "q_tilde"))
    return plots


def _bound(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """||q_tilde||^2 against the bound (40)."""
    plots = []
    curves = bound_curves(results, checks)
    for g, cases in results.groups().items():
        have = [c for c in cases if c.name in curves]
        if not have:
            continue
        n = len(have)
        fig = Figure(4 * n + 1, 3.8)
        axs = fig.subplots(1, n, top=0.75, wspace=0.3)[0]
        for a, c in zip(axs, have):
            a.set_yscale("log")
            a.xlabel = "t [s]"
            d = c.data
            tb, b = curves[c.name]
            n2 = np.asarray(d["q_tilde_norm"]) ** 2
            a.plot(d["t"], n2, label="||q_tilde||^2")
            a.plot(tb, b, label="bound (40)", dashed=True)
            a.title = f"beta = {c.beta:g}"
            lo = max(float(np.min(n2[n2 > 0])) if np.any(n2 > 0) else 1e-12, 1e-14)
            fin = b[np.isfinite(b)]
            hi = max(float(n2.max()), float(fin.max()) if fin.size else 0.0, lo)
            a.ylim = (lo / 10, hi * 10)
        axs[0].ylabel = "rad^2"
        axs[0].legend(fontsize=8)  # one legend: the same two lines in every axes
        fig.suptitle(f"||q_tilde||^2 and the bound (40), case {g}: q_tilde(0) = {_qt0(cases[0])}")
        f = f"bound_{g}.svg"
        _save(fig, out / f)
        plots.append(Plot(f, f"Bound (40), case {g}", "||q_tilde(t)||^2 (solid) under the right-hand side of "
                                                       "(40) with each beta's smallest delta (dashed)", "bound"))
    return plots


def _inputs(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """u_P and I_P: log time axis (the current transient lives in the first microseconds)."""
    plots = []
    for g, cases in results.groups().items():
        fig = Figure(9, 6)
        axs = fig.subplots(2, 2, top=0.75, wspace=0.3, sharex=True)
        for i in range(2):
            axs[0, i].ylabel = f"u_P{i + 1} [V]"
            axs[1, i].ylabel = f"I_P{i + 1} [A]"
            axs[1, i].xlabel = "t [s] (log scale)"
            axs[0, i].set_yscale("symlog", linthresh=10.0)
            axs[1, i].set_yscale("symlog", linthresh=1.0)
        for a in axs.flat:
            a.set_xscale("log")
        for a in axs.flat:
            a.edge_label = T0_LABEL
        for c in cases:
            d = c.data   # (t = 0 included: the log time axis draws it on its left edge)
            for i in range(2):
                axs[0, i].plot(d["t"], d[f"u_P[{i + 1}]"], label=f"beta = {c.beta:g}", lw=0.9)
                axs[1, i].plot(d["t"], d[f"I_P[{i + 1}]"], label=f"beta = {c.beta:g}", lw=0.9)
        axs[0, 0].legend(fontsize=8)  # one legend: the same lines in the four axes
        fig.suptitle(f"Armature voltages and currents, case {g}: q_tilde(0) = {_qt0(cases[0])}\n"
                     f"(log time, the values at t = 0 as diamonds on its left edge; symmetric-log values)"
                     f"{tolerance_text(cases[0])}")
        f = f"inputs_{g}.svg"
        _save(fig, out / f)
        plots.append(Plot(f, f"u_P and I_P, case {g}", "log time axis, the values at t = 0 as diamonds on its "
                                                          "left edge; symmetric-log values; the peaks over every "
                                                          "step are in the cases table", "inputs"))
    return plots


def tolerance_text(case) -> str:  # noqa: ANN001
    """'; rtol = .., atol = ..' for an error-controlled run (the tolerance it ran with), else ''."""
    tol = case.extra.get("tolerance") if hasattr(case, "extra") else None
    if not tol:
        return ""
    return f"; {case.extra.get('coupling', 'newton')}, rtol = {tol['rtol']:g}, atol = {tol['atol']:g}"


def _drive(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """On a drive: commanded against applied voltage, measured against true angle (output/drive.py)."""
    return [Plot(f, title, caption, "drive") for f, title, caption in drive.figures(results, out)]


_DRAW = {"trajectory": _trajectory, "q_tilde": _q_tilde, "bound": _bound, "inputs": _inputs, "drive": _drive}
