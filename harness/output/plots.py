"""The figures of a results folder (matplotlib, Agg backend, PNG), analogues of the paper's.

- ``fig3_trajectory.png``: the desired trajectory q_d(t), q_d_dot(t) (Fig. 3).
- ``q_tilde_<case>.png``: q_tilde_1 and q_tilde_2 in deg against t, one line per beta; for the
  case q_tilde(0) = [5, -5] deg this is Fig. 4, for q_tilde(0) = 0 Fig. 5.
- ``bound_<case>.png``: ||q_tilde||^2 against the bound (40) for each beta, when the checks
  carry the bound curve (``Check.curves['bound']``); skipped otherwise.
- ``inputs_<case>.png``: u_P and I_P against t on a log time axis, symmetric-log values (the
  initial transient, microseconds long, is orders of magnitude above the tracking phase).

Each file is written atomically. ``make_plots`` returns the list of Plot entries for the report;
``parts`` selects some of the four kinds (PARTS), so that a caller can draw the ones that need no
check results while the checks run (harness/cli.py).
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.output.results import Case, Results, atomic_write_bytes

DEG = 180.0 / math.pi
PARTS = ("trajectory", "q_tilde", "bound", "inputs")  # in the report's order
MAX_TICKS = 9        # major ticks on a log axis (every other decade or sparser beyond)
PNG_COMPRESSION = 1  # zlib level: 6 (PIL's default) took 0.03 s a figure for files 15 % smaller


@dataclass
class Plot:
    file: str
    title: str
    caption: str
    part: str = ""


def in_report_order(plots: list[Plot]) -> list[Plot]:
    return sorted(plots, key=lambda p: PARTS.index(p.part) if p.part in PARTS else len(PARTS))


def preload() -> None:
    """Import the parts of matplotlib the figures use (ahead of time, see harness/cli.py)."""
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401
    import matplotlib.ticker  # noqa: F401


def figure(w: float, h: float, top: float = 0.45, hspace: float = 0.12, wspace: float = 0.25):  # noqa: ANN202
    """A w x h inch figure with fixed margins (top: inches for the title). Fixed, not
    matplotlib's constrained layout: that measured every tick label and took half of the time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h), dpi=110)
    fig.subplots_adjust(left=0.85 / w, right=1.0 - 0.15 / w, bottom=0.55 / h, top=1.0 - top / h,
                        hspace=hspace, wspace=wspace)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> None:  # noqa: ANN001
    buf = io.BytesIO()
    fig.savefig(buf, format="png", pil_kwargs={"compress_level": PNG_COMPRESSION})
    atomic_write_bytes(path, buf.getvalue())


class Reused:
    """One figure of a given layout, redrawn for each group: the axes, their ticks and the
    text layouts are made once (for a figure with 4 axes, making them was a third of its time).
    ``get(key, make)`` returns the figure and its axes for the layout key, made by make() the
    first time and cleared of the previous group's lines and legends (the colour cycle restarted)
    after that; ``rescale(axes)`` after drawing fits the limits to the new lines, as a fresh
    figure's autoscaling does (test_plots: the same pixels as a fresh figure)."""

    def __init__(self) -> None:
        self._made: dict[object, tuple] = {}

    def get(self, key: object, make):  # noqa: ANN001, ANN201 (make: () -> (Figure, axes array))
        if key not in self._made:
            self._made[key] = make()
            return self._made[key]
        fig, axs = self._made[key]
        for a in np.atleast_1d(axs).flat:
            for artist in list(a.lines):
                artist.remove()
            if a.legend_ is not None:
                a.legend_.remove()
            a.set_prop_cycle(None)
        return fig, axs

    @staticmethod
    def rescale(axs) -> None:  # noqa: ANN001
        for a in np.atleast_1d(axs).flat:
            a.relim()
            a.autoscale_view()


_SUPERSCRIPT = str.maketrans("-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079")


def power_label(v: float, _pos: object = None) -> str:
    """A log-axis tick label as plain text, 10 with a Unicode superscript exponent ("10\u207b\u2076",
    "-10\u00b3", "0"; the 2 and 5 between powers, on an axis spanning less than two decades:
    "2", "0.05", "5\u00d710\u2076"): matplotlib's default ($10^{-6}$) goes through mathtext,
    whose parser and layout were a third of the figures' time."""
    if v == 0 or not math.isfinite(v):
        return "0" if v == 0 else ""
    k = math.floor(math.log10(abs(v)) + 1e-9)
    m = abs(v) / 10.0 ** k
    sign = "-" if v < 0 else ""
    if abs(m - 1.0) < 1e-9:
        return sign + "10" + str(k).translate(_SUPERSCRIPT)
    if -2 <= k <= 2:
        return f"{v:g}"
    return f"{sign}{m:g}\u00d710" + str(k).translate(_SUPERSCRIPT)


def power_ticks(vmin: float, vmax: float, linthresh: float | None = None, max_ticks: int = MAX_TICKS) -> list[float]:
    """Tick positions of a log axis (linthresh None) or a symmetric-log one: the powers of ten
    in [vmin, vmax] (and 0 on a symlog axis, the powers from linthresh up on either side), every
    s-th decade (k a multiple of s) with the smallest s that leaves at most max_ticks. When fewer
    than two powers fall in the range, 2 and 5 times the powers too (an axis within one decade
    would otherwise have one label or none)."""
    lo, hi = min(vmin, vmax), max(vmin, vmax)
    if linthresh is None:
        if not (hi > 0 and math.isfinite(hi)):
            return []
        lo = lo if lo > 0 and math.isfinite(lo) else hi / 10
        ks = [(1, k) for k in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)]
        zero = False
    else:
        k0 = round(math.log10(linthresh))
        top = max(abs(lo), abs(hi), linthresh)
        k1 = math.ceil(math.log10(top)) if math.isfinite(top) else k0
        ks = [(sg, k) for sg in (-1, 1) for k in range(k0, k1 + 1)]
        zero = lo <= 0 <= hi
    # (on a symlog axis also +-5 linthresh / 10, in its linear part: 1 and 2 would crowd 0 there)
    below = [sg * 0.5 * linthresh for sg in (-1, 1)] if linthresh is not None else []
    fills = [[v for v in below if lo <= v <= hi]
             + [sg * m * 10.0 ** k for sg, k in ks for m in ms if lo <= sg * m * 10.0 ** k <= hi]
             for ms in ((1.0, 2.0, 5.0), (1.0, 5.0))]
    ks = [(sg, k) for sg, k in ks if lo <= sg * 10.0 ** k <= hi]
    if len(ks) < 2:
        for fill in fills:
            if len(fill) + zero <= max_ticks:
                return sorted(fill + ([0.0] if zero else []))
    for s in range(1, 400):
        kept = [sg * 10.0 ** k for sg, k in ks if k % s == 0]
        if len(kept) + zero <= max_ticks:
            break
    return sorted(kept + ([0.0] if zero else []))


def log_ticks(a, x: bool = False, y: bool = False) -> None:  # noqa: ANN001 (matplotlib Axes)
    """Major ticks only, at most MAX_TICKS of them (power_ticks), labelled by power_label: on
    log/symlog axes matplotlib otherwise makes hundreds of minor ticks and a tick (label, grid
    line) per decade, the most of a figure's time, and mathtext labels."""
    from matplotlib.ticker import FuncFormatter, Locator, NullLocator

    class PowerLocator(Locator):
        def __init__(self, axis_) -> None:  # noqa: ANN001
            self._of = axis_

        def __call__(self) -> list[float]:
            vmin, vmax = self._of.get_view_interval()
            return self.tick_values(vmin, vmax)

        def tick_values(self, vmin: float, vmax: float) -> list[float]:
            scale = self._of.get_scale()
            th = self._of.get_transform().linthresh if scale == "symlog" else None
            return power_ticks(vmin, vmax, th) if scale in ("log", "symlog") else []

    for on, axis in ((x, a.xaxis), (y, a.yaxis)):
        if on:
            axis.set_major_locator(PowerLocator(axis))
            axis.set_minor_locator(NullLocator())
            axis.set_major_formatter(FuncFormatter(power_label))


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
    fig = figure(7, 5, top=0.55)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for i in range(2):
        ax1.plot(t, qd[:, i] * DEG, label=f"q_d{i + 1}")
        ax2.plot(t, qdd[:, i] * DEG, label=f"q_d_dot{i + 1}")
    ax1.set_ylabel("q_d [deg]")
    ax2.set_ylabel("q_d_dot [deg/s]")
    ax2.set_xlabel("t [s]")
    for a in (ax1, ax2):
        a.grid(True, alpha=0.3)
        a.legend()
    desc = c0.trajectory
    if desc.get("type") == "exponential":
        sub = (f"q_f + (q_d(0) - q_f)(1 + a t) e^(-a t), q_d(0) = {np.round(desc['q_d0_deg'], 6).tolist()} deg, "
               f"q_f = {np.round(desc['q_f_deg'], 6).tolist()} deg, a = {desc['a']:g} 1/s")
    else:
        sub = f"from {desc.get('file', 'a CSV file')}"
    ax1.set_title("Desired trajectory (analogue of Fig. 3)\n" + sub, fontsize=9)
    _save(fig, out / "fig3_trajectory.png")
    return [Plot("fig3_trajectory.png", "Desired trajectory (Fig. 3)", sub, "trajectory")]


def _q_tilde(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """Figs. 4 and 5: q_tilde per beta."""
    plots = []
    figs = Reused()

    def make():  # noqa: ANN202
        fig = figure(7, 5.5)
        axs = fig.subplots(2, 1, sharex=True)
        for i, a in enumerate(axs):
            a.set_ylabel(f"q_tilde{i + 1} [deg]")
            a.grid(True, alpha=0.3)
        axs[1].set_xlabel("t [s]")
        return fig, axs

    for g, cases in results.groups().items():
        fig, axs = figs.get("q_tilde", make)
        for c in cases:
            d = c.data
            for i, a in enumerate(axs):
                a.plot(d["t"], (d[f"q[{i + 1}]"] - d[f"q_d[{i + 1}]"]) * DEG, label=f"beta = {c.beta:g}", lw=1.0)
        figs.rescale(axs)
        axs[0].legend()  # one legend: the same lines in both axes
        lab = _fig_label(cases[0].q_tilde0_deg)
        axs[0].set_title(f"Tracking error, case {g}: q_tilde(0) = {_qt0(cases[0])} ({lab})", fontsize=10)
        f = f"q_tilde_{g}.png"
        _save(fig, out / f)
        plots.append(Plot(f, f"Tracking error, case {g} ({lab})", f"q_tilde_1 (top) and q_tilde_2 for each beta, "
                                                                    f"q_tilde(0) = {_qt0(cases[0])}", "q_tilde"))
    return plots


def _bound(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """||q_tilde||^2 against the bound (40)."""
    plots = []
    curves = bound_curves(results, checks)
    figs = Reused()

    def make(n: int):  # noqa: ANN202
        fig = figure(4 * n + 1, 3.8, top=0.6)
        axs = np.atleast_1d(fig.subplots(1, n))
        for a in axs:
            a.set_yscale("log")
            a.set_xlabel("t [s]")
            log_ticks(a, y=True)
            a.grid(True, alpha=0.3)
        axs[0].set_ylabel("rad^2")
        return fig, axs

    for g, cases in results.groups().items():
        have = [c for c in cases if c.name in curves]
        if not have:
            continue
        fig, axs = figs.get(len(have), lambda: make(len(have)))
        for a, c in zip(axs, have):
            d = c.data
            tb, b = curves[c.name]
            n2 = np.asarray(d["q_tilde_norm"]) ** 2
            a.plot(d["t"], np.maximum(n2, 1e-300), label="||q_tilde||^2", lw=1.0)
            a.plot(tb, b, "--", label="bound (40)", lw=1.0)
            a.set_title(f"beta = {c.beta:g}", fontsize=10)
        figs.rescale(axs)
        for a, c in zip(axs, have):
            n2 = np.asarray(c.data["q_tilde_norm"]) ** 2
            b = curves[c.name][1]
            lo = max(float(np.min(n2[n2 > 0])) if np.any(n2 > 0) else 1e-12, 1e-14)
            fin = b[np.isfinite(b)]
            hi = max(float(n2.max()), float(fin.max()) if fin.size else 0.0, lo)
            a.set_ylim(lo / 10, hi * 10)
        axs[0].legend(fontsize=8)  # one legend: the same two lines in every axes
        fig.suptitle(f"||q_tilde||^2 and the bound (40), case {g}: q_tilde(0) = {_qt0(cases[0])}", fontsize=10)
        f = f"bound_{g}.png"
        _save(fig, out / f)
        plots.append(Plot(f, f"Bound (40), case {g}", "||q_tilde(t)||^2 (solid) under the right-hand side of "
                                                       "(40) with each beta's smallest delta (dashed)", "bound"))
    return plots


def _inputs(results: Results, out: Path, checks: list | None) -> list[Plot]:
    """u_P and I_P: log time axis (the current transient lives in the first microseconds)."""
    plots = []
    figs = Reused()

    def make():  # noqa: ANN202
        fig = figure(9, 6, top=0.6, wspace=0.3)
        axs = fig.subplots(2, 2, sharex=True)
        for i in range(2):
            axs[0, i].set_ylabel(f"u_P{i + 1} [V]")
            axs[1, i].set_ylabel(f"I_P{i + 1} [A]")
            axs[1, i].set_xlabel("t [s] (log scale)")
            axs[0, i].set_yscale("symlog", linthresh=10.0)
            axs[1, i].set_yscale("symlog", linthresh=1.0)
        for a in axs.flat:
            a.set_xscale("log")
            log_ticks(a, x=True, y=True)
            a.grid(True, alpha=0.3)
        return fig, axs

    for g, cases in results.groups().items():
        fig, axs = figs.get("inputs", make)
        for c in cases:
            d = c.data
            pos = d["t"] > 0
            for i in range(2):
                axs[0, i].plot(d["t"][pos], d[f"u_P[{i + 1}]"][pos], label=f"beta = {c.beta:g}", lw=0.9)
                axs[1, i].plot(d["t"][pos], d[f"I_P[{i + 1}]"][pos], label=f"beta = {c.beta:g}", lw=0.9)
        figs.rescale(axs)
        axs[0, 0].legend(fontsize=8)  # one legend: the same lines in the four axes
        fig.suptitle(f"Armature voltages and currents, case {g}: q_tilde(0) = {_qt0(cases[0])}\n"
                     f"(log time, symmetric-log values; u_P(0) is in the cases table){tolerance_text(cases[0])}",
                     fontsize=10)
        f = f"inputs_{g}.png"
        _save(fig, out / f)
        plots.append(Plot(f, f"u_P and I_P, case {g}", "log time axis from the first step, symmetric-log "
                                                          "values; the peaks over every step are in the cases table",
                          "inputs"))
    return plots


def tolerance_text(case) -> str:  # noqa: ANN001
    """'; rtol = .., atol = ..' for an error-controlled run (the tolerance it ran with), else ''."""
    tol = case.extra.get("tolerance") if hasattr(case, "extra") else None
    if not tol:
        return ""
    return f"; {case.extra.get('coupling', 'newton')}, rtol = {tol['rtol']:g}, atol = {tol['atol']:g}"


_DRAW = {"trajectory": _trajectory, "q_tilde": _q_tilde, "bound": _bound, "inputs": _inputs}
