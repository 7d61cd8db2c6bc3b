"""Line figures written as SVG text: axes with linear, log and symmetric-log scales, ticks, grid,
lines, legends and titles, and nothing else.

Why not matplotlib: the paper's ten figures took about 2.3 s of CPU in matplotlib (text layout,
glyph rasterisation, transforms, PNG encoding), plus 0.8 s to import it, the larger part of
``harness paper``. Written directly, they take a few hundredths of a second, and a viewer (any
browser, GitHub, VS Code) draws them sharp at every zoom.

What a line keeps: its points in pixel coordinates, reduced per column of half a pixel to the
first, last, lowest and highest point of the column (M4 aggregation; Jugel et al., VLDB 2014).
A line drawn through those covers exactly the pixels the full line covers, so a transient of one
step is drawn, not skipped, whatever the number of rows (``m4_keep``; tests/test_svg.py).

What a reader can always see:
- a line that would lie on an earlier one (q_d_dot1 = q_d_dot2, say) over almost all of the
  earlier one's length is drawn with the next dash pattern, and so is its legend entry (in
  every axes, when the legend is another axes'): both show, and no legend entry names an
  invisible line (``COVERED``);
- a point a log x axis cannot show (x <= 0: t = 0 on a log time axis) is a marker on the
  axis' left edge, with a legend entry saying so (``Axes.edge_label``), not dropped;
- histograms are step outlines, one dash pattern per data set, and scatter markers are hollow,
  one shape per data set: nothing is translucent, so overlaps mix no colours.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

PX_PER_IN = 96.0            # SVG user units (CSS pixels) per inch
PX_PER_PT = PX_PER_IN / 72.0
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",   # the usual tab10 cycle
           "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")
FONT = "DejaVu Sans, Verdana, Arial, Helvetica, sans-serif"
CHAR_EM = 0.62              # a label character's mean advance in em (DejaVu Sans digits: 0.636)
COLUMNS_PER_PX = 2          # M4 columns per pixel
MAX_TICKS = 9               # major ticks on a log axis (every other decade or sparser beyond)
X_TICK_PX, Y_TICK_PX = 60.0, 30.0   # the least room between tick labels along x, along y
GENERATOR = "written by harness/output/svg.py"   # in every file: what a clean-up may delete
MARGIN = 0.05               # autoscale margin, a fraction of the data span (matplotlib's too)
# dash patterns in line widths (matplotlib's), and their names for a legend
DASHES = ((), (3.7, 1.6), (1.0, 1.65), (6.4, 1.6, 1.0, 1.6), (2.5, 2.5))
DASH_NAMES = ("solid", "dashed", "dotted", "dash-dot", "open dashed")
RESTYLE = (4, 2, 3, 1)      # the patterns for a line that would hide another: the widest gaps first
MARKERS = ("circle", "square", "diamond", "large circle")   # a scatter's k-th data set: hollow MARKERS[k]
# each marker's half-size in radii: each one around the ones before it (the square around the
# circle, the diamond around the square's corners at 1.45 sqrt(2) r, the large circle around its corners at 3 r)
MARKER_REACH = {"circle": 1.0, "square": 1.45, "diamond": 3.0, "large circle": 3.2}
COVERED = 0.9               # a line that lies within a line width of a later one over this share
                            # of its length would be hidden by it: the later one gets a dash
EDGE_LABEL = "x <= 0: on the left edge"   # the legend entry of the points a log x axis cannot show


# --------------------------------------------------------------------------------- tick labels

_SUPERSCRIPT = str.maketrans("-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079")


def power_label(v: float, _pos: object = None, plain: bool = False) -> str:
    """A log-axis tick label as plain text, 10 with a Unicode superscript exponent ("10\u207b\u2076",
    "-10\u00b3", "0"; the 2 and 5 between powers, on an axis spanning less than two decades:
    "2", "0.05", "5\u00d710\u2076"). plain: the powers from 0.01 to 100 as plain numbers too (on
    an axis that labels 2 and 5 plainly: "5, 10, 20", not "5, 10\u00b9, 20")."""
    if v == 0 or not math.isfinite(v):
        return "0" if v == 0 else ""
    k = math.floor(math.log10(abs(v)) + 1e-9)
    m = abs(v) / 10.0 ** k
    sign = "-" if v < 0 else ""
    if abs(m - 1.0) < 1e-9 and not (plain and -2 <= k <= 2):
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


def linear_ticks(vmin: float, vmax: float, max_ticks: int) -> tuple[list[float], float]:
    """(ticks, step): the multiples of the smallest step of 1, 2, 2.5 or 5 times a power of ten
    that leaves at most max_ticks of them in [vmin, vmax]."""
    lo, hi = min(vmin, vmax), max(vmin, vmax)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return ([lo] if math.isfinite(lo) else []), 1.0
    k = math.floor(math.log10((hi - lo) / max(max_ticks, 1)))
    for kk in (k, k + 1, k + 2):
        for m in (1.0, 2.0, 2.5, 5.0):
            step = m * 10.0 ** kk
            first, last = math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9)
            if last - first + 1 <= max_ticks:
                return [i * step for i in range(first, last + 1)], step
    step = 10.0 ** (k + 3)
    return [math.ceil(lo / step) * step], step


def linear_label(v: float, step: float) -> str:
    """A linear tick label with the decimals the step needs ("0.25", "-4"); "3\u00d710\u207b\u2077"
    when the values are very small or very large."""
    if abs(v) < step * 1e-6:
        v = 0.0            # (rounding noise, and no "-0")
    big = max(abs(v), step) >= 1e5 or max(abs(v), step) < 1e-3
    if big and v == 0.0:
        return "0"
    ks = math.floor(math.log10(step) + 1e-9)
    extra = 1 if round(step / 10.0 ** ks, 6) == 2.5 else 0   # (2.5 x 10^ks: one more digit)
    if big:   # m x 10^k, m with the digits the step needs (1.02, 1.025, not 3 significant digits)
        k = math.floor(math.log10(abs(v)) + 1e-9)
        return f"{v / 10.0 ** k:.{max(0, k - ks + extra)}f}\u00d710" + str(k).translate(_SUPERSCRIPT)
    return f"{v:.{max(0, -ks + extra)}f}"


# ------------------------------------------------------------------------------------- scales

class Scale:
    """Data values to a linear 'scale space' (forward) in which the axis is uniform."""
    name = "linear"

    def forward(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v, dtype=float)

    def inverse(self, u: float) -> float:
        """The data value at scale-space u (for the limits of an autoscaled axis)."""
        return u

    def ticks(self, lo: float, hi: float, room: int) -> list[tuple[float, str]]:
        """(value, label) of the ticks in [lo, hi] (data values); room: how many labels fit."""
        vals, step = linear_ticks(lo, hi, max(3, min(11, room)))
        return [(v, linear_label(v, step)) for v in vals]


class LogScale(Scale):
    name = "log"

    def forward(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)

    def inverse(self, u: float) -> float:
        return 10.0 ** min(u, 308.0)

    def ticks(self, lo: float, hi: float, room: int) -> list[tuple[float, str]]:
        return _or_linear(power_ticks(lo, hi, max_ticks=max(3, min(MAX_TICKS, room))), lo, hi, room)


class SymLogScale(Scale):
    """Linear within +-linthresh (one unit of scale space per linthresh), a decade per unit beyond."""
    name = "symlog"

    def __init__(self, linthresh: float) -> None:
        self.linthresh = float(linthresh)

    def forward(self, v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        a = np.abs(v) / self.linthresh
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(a <= 1.0, v / self.linthresh, np.sign(v) * (1.0 + np.log10(np.maximum(a, 1.0))))

    def inverse(self, u: float) -> float:
        if abs(u) <= 1.0:
            return u * self.linthresh
        return math.copysign(min(self.linthresh * 10.0 ** min(abs(u) - 1.0, 308.0), 1.7e308), u)

    def ticks(self, lo: float, hi: float, room: int) -> list[tuple[float, str]]:
        return _or_linear(power_ticks(lo, hi, self.linthresh, max(3, min(MAX_TICKS, room))), lo, hi, room)


def _or_linear(powers: list[float], lo: float, hi: float, room: int) -> list[tuple[float, str]]:
    """Power ticks, or, when fewer than two fall in [lo, hi] (31 to 47, say), evenly spaced ones:
    an axis always gets labels."""
    if len(powers) >= 2 or not (math.isfinite(lo) and math.isfinite(hi)):
        def mantissa(v: float) -> float:
            return abs(v) / 10.0 ** math.floor(math.log10(abs(v)) + 1e-9)
        plain = any(v != 0 and abs(mantissa(v) - 1.0) > 1e-9 for v in powers)   # 2s or 5s among them
        return [(v, power_label(v, plain=plain)) for v in powers]
    vals, step = linear_ticks(lo, hi, max(2, min(5, room)))
    return [(v, linear_label(v, step)) for v in vals]


def scale(name: str, linthresh: float | None = None) -> Scale:
    if name == "linear":
        return Scale()
    if name == "log":
        return LogScale()
    if name == "symlog":
        return SymLogScale(linthresh if linthresh is not None else 1.0)
    raise ValueError(f"unknown axis scale {name!r}")


# ------------------------------------------------------------------------------ decimation (M4)

def m4_keep(x: np.ndarray, y: np.ndarray, columns_per_px: float = COLUMNS_PER_PX) -> np.ndarray:
    """Indices of the points to draw of a line with pixel coordinates x (monotone), y: in each
    column of 1/columns_per_px pixels its first, last, lowest and highest point. All indices
    when x goes back and forth."""
    n = len(x)
    if n <= 4:
        return np.arange(n)
    dx = np.diff(x)
    if np.any(dx < 0):
        if np.all(dx <= 0):   # a line drawn right to left: the same columns, mirrored
            return n - 1 - m4_keep(x[::-1], y[::-1], columns_per_px)[::-1]
        return np.arange(n)
    col = np.floor(np.asarray(x) * columns_per_px).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
    ends = np.r_[starts[1:], n] - 1
    order = np.lexsort((y, col))     # by column, then y: a column's lowest y first, highest last
    keep = np.sort(np.concatenate([starts, ends, order[starts], order[ends]]))
    # np.unique's result, without it: numpy's unique imports numpy.ma (20-30 ms in each process
    # that draws a figure)
    return keep[np.r_[True, keep[1:] != keep[:-1]]]


def escape(text: str) -> str:
    """xml.sax.saxutils.escape's text (&, <, >), without importing it: saxutils imports
    urllib.request, http.client and email (15-20 ms)."""
    return text.replace("&", "&amp;").replace(">", "&gt;").replace("<", "&lt;")


# ---------------------------------------------------------------------------------- the figure

@dataclass
class Line:
    """A drawn data set: a line through (x, y); kind "bars": a histogram (x the bin edges, y the
    counts), drawn as a step outline; kind "points": unconnected hollow markers. dash: an index
    of DASHES (0: solid); marker: an index of MARKERS."""
    x: np.ndarray
    y: np.ndarray
    label: str | None
    colour: str
    width: float
    dash: int = 0
    kind: str = "line"
    marker: int = 0
    fills: list[list[str]] | None = None     # kind "cells": a colour per cell, rows along y
    crossed: np.ndarray | None = None        # kind "cells": the cells drawn crossed out


@dataclass
class Axes:
    """One plot area: box (left, top, width, height) in pixels."""
    box: tuple[float, float, float, float]
    xscale: Scale = field(default_factory=Scale)
    yscale: Scale = field(default_factory=Scale)
    lines: list[Line] = field(default_factory=list)
    title: str = ""
    title_pt: float = 10.0
    xlabel: str = ""
    ylabel: str = ""
    label_pt: float = 10.0       # the tick labels' and axis labels' size
    ylim: tuple[float, float] | None = None
    xlim: tuple[float, float] | None = None
    legend_pt: float | None = None
    show_xticklabels: bool = True
    share_x: list["Axes"] | None = None
    edge_label: str = EDGE_LABEL   # the legend's words for the markers on the left edge

    def set_xscale(self, name: str, linthresh: float | None = None) -> None:
        self.xscale = scale(name, linthresh)

    def set_yscale(self, name: str, linthresh: float | None = None) -> None:
        self.yscale = scale(name, linthresh)

    def plot(self, x, y, label: str | None = None, lw: float = 1.0, dashed: bool = False,  # noqa: ANN001
             colour: str | None = None) -> Line:
        c = colour or COLOURS[len(self.lines) % len(COLOURS)]
        ln = Line(np.asarray(x, dtype=float), np.asarray(y, dtype=float), label, c, lw, 1 if dashed else 0)
        self.lines.append(ln)
        return ln

    def hist(self, values, bins, label: str | None = None) -> Line:  # noqa: ANN001
        """A histogram of values over bins (a count or the edges): a step outline, the k-th of
        the axes with the dash pattern DASHES[k] (DASH_NAMES[line.dash] names it)."""
        v = np.asarray(values, dtype=float)
        counts, edges = np.histogram(v[np.isfinite(v)], bins=bins)
        c = COLOURS[len(self.lines) % len(COLOURS)]
        k = sum(1 for ln in self.lines if ln.kind == "bars")
        ln = Line(edges.astype(float), counts.astype(float), label, c, 1.2, k % len(DASHES), "bars")
        self.lines.append(ln)
        return ln

    def scatter(self, x, y, label: str | None = None, size_px: float = 2.5) -> Line:  # noqa: ANN001
        """Hollow markers, the k-th data set of the axes as MARKERS[k]."""
        c = COLOURS[len(self.lines) % len(COLOURS)]
        k = sum(1 for ln in self.lines if ln.kind == "points")
        ln = Line(np.asarray(x, dtype=float), np.asarray(y, dtype=float), label, c, size_px, 0, "points",
                  k % len(MARKERS))
        self.lines.append(ln)
        return ln

    def heatmap(self, x_edges, y_edges, fills: list[list[str]], crossed=None, gap: float = 0.5) -> Line:  # noqa: ANN001
        """Filled cells between the edges (len(y_edges) - 1 rows of len(x_edges) - 1 colours);
        crossed: a boolean array of that shape, the cells to cross out (a diverged run, say);
        gap: the white line between cells [px] (0: none, a colour bar)."""
        x, y = np.asarray(x_edges, dtype=float), np.asarray(y_edges, dtype=float)
        if len(fills) != len(y) - 1 or any(len(r) != len(x) - 1 for r in fills):
            raise ValueError(f"heatmap: {len(y) - 1} x {len(x) - 1} cells need as many colours")
        mark = None if crossed is None else np.asarray(crossed, dtype=bool).reshape(len(y) - 1, len(x) - 1)
        ln = Line(x, y, None, "#000000", float(gap), 0, "cells", 0, [list(r) for r in fills], mark)
        self.lines.append(ln)
        return ln

    def legend(self, fontsize: float = 10.0) -> None:
        self.legend_pt = fontsize

    # -- limits
    def _data_range(self, axis: str) -> tuple[float, float] | None:
        sc = self.xscale if axis == "x" else self.yscale
        lo, hi = math.inf, -math.inf
        for ln in self.lines:
            if ln.kind == "bars":   # the edges along x; from 0 to the highest count along y
                u = sc.forward(ln.x if axis == "x" else np.r_[0.0, ln.y])
            elif ln.kind == "cells":   # the edges
                u = sc.forward(ln.x if axis == "x" else ln.y)
            else:
                u = sc.forward(ln.x if axis == "x" else ln.y)
                if axis == "y":   # only the points drawn: x on the axis, or on its left edge
                    u = np.where(np.isfinite(self.xscale.forward(ln.x)) | self.at_left_edge(ln), u, np.nan)
            u = u[np.isfinite(u)]
            if u.size:
                lo, hi = min(lo, float(u.min())), max(hi, float(u.max()))
        return (lo, hi) if lo <= hi else None

    def at_left_edge(self, ln: Line) -> np.ndarray:
        """The points of a line that a log x axis cannot show (x <= 0): drawn on its left edge."""
        if ln.kind != "line" or self.xscale.name != "log":
            return np.zeros(len(ln.x), dtype=bool)
        return np.isfinite(ln.x) & (ln.x <= 0) & np.isfinite(self.yscale.forward(ln.y))

    def limits(self, axis: str) -> tuple[float, float]:
        """The axis limits in scale space: the set ones, or the data's with a 5 % margin."""
        sc = self.xscale if axis == "x" else self.yscale
        fixed = self.xlim if axis == "x" else self.ylim
        if fixed is not None:
            a, b = (float(sc.forward(np.array([v], dtype=float))[0]) for v in fixed)
            if math.isfinite(a) and math.isfinite(b) and a != b:   # (else: as if not set)
                return (a, b) if a < b else (b, a)
        group = (self.share_x or [self]) if axis == "x" else [self]
        ranges = [r for r in (ax._data_range(axis) for ax in group) if r is not None]
        if not ranges:
            return (0.0, 1.0)
        lo, hi = min(r[0] for r in ranges), max(r[1] for r in ranges)
        if not math.isfinite(hi - lo):   # (values near the float limit: a margin would overflow)
            return lo, hi
        if hi - lo <= 1e-12 * max(abs(lo), abs(hi)) or hi == lo:
            d = abs(lo) * 0.05 if lo != 0 else 1.0
            return lo - d, hi + d
        m = (hi - lo) * MARGIN
        return lo - m, hi + m


class Figure:
    """A w x h inch figure; ``subplots`` lays out a grid of Axes with fixed margins (inches)."""

    def __init__(self, w: float, h: float) -> None:
        self.w, self.h = w * PX_PER_IN, h * PX_PER_IN
        self.axes: list[Axes] = []
        self.suptitle_text: str = ""
        self.suptitle_pt = 10.0

    def subplots(self, nrows: int, ncols: int, left: float = 0.85, right: float = 0.15,
                 bottom: float = 0.55, top: float = 0.45, hspace: float = 0.12, wspace: float = 0.25,
                 sharex: bool = False) -> np.ndarray:
        """nrows x ncols Axes (an array of that shape); hspace and wspace as fractions of the
        mean axes height and width (matplotlib's meaning)."""
        L, R, B, T = (v * PX_PER_IN for v in (left, right, bottom, top))
        aw_all, ah_all = self.w - L - R, self.h - T - B
        aw = aw_all / (ncols + wspace * (ncols - 1))
        ah = ah_all / (nrows + hspace * (nrows - 1))
        grid = np.empty((nrows, ncols), dtype=object)
        for i in range(nrows):
            for j in range(ncols):
                ax = Axes((L + j * aw * (1 + wspace), T + i * ah * (1 + hspace), aw, ah))
                ax.show_xticklabels = not sharex or i == nrows - 1
                grid[i, j] = ax
                self.axes.append(ax)
        if sharex:
            for j in range(ncols):
                col = list(grid[:, j])
                for ax in col:
                    ax.share_x = col
        return grid

    def suptitle(self, text: str, fontsize: float = 10.0) -> None:
        self.suptitle_text, self.suptitle_pt = text, fontsize

    def dashes(self) -> dict[int, int]:
        """id(line) -> the dash pattern it is drawn with: its own, or, for a line that would hide
        an earlier line of the same pattern (within a line width over COVERED of the earlier
        one's length), the first pattern of RESTYLE none of the lines it covers has. In an axes without a
        legend of its own (another axes' legend names its colours: a colour is a data set), that
        pattern then for every line of its colour in the figure, so the legend shows it."""
        dash = {id(ln): ln.dash for ax in self.axes for ln in ax.lines}
        by_colour: dict[str, int] = {}   # restyled in an axes whose colours another one's legend names
        for ax in self.axes:
            drawn = [(ln, *_pixels(ax, ln)) for ln in ax.lines if ln.kind == "line"]
            for j, (lj, xj, yj) in enumerate(drawn):
                under = [li for li, xi, yi in drawn[:j]
                         if covered(xi, yi, xj, yj, 0.5 * (li.width + lj.width) * PX_PER_PT + 0.5) >= COVERED]
                if any(dash[id(li)] == dash[id(lj)] for li in under):
                    taken = {dash[id(li)] for li in under}
                    dash[id(lj)] = next((k for k in RESTYLE if k not in taken and k != lj.dash), 1)
                    if ax.legend_pt is None:
                        by_colour[lj.colour] = dash[id(lj)]
        for ax in self.axes:
            for ln in ax.lines:
                if ln.kind == "line" and ln.colour in by_colour and ln.dash == 0:
                    dash[id(ln)] = by_colour[ln.colour]
        return dash

    def svg(self) -> str:
        out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.w:.0f}" height="{self.h:.0f}" '
               f'viewBox="0 0 {self.w:.0f} {self.h:.0f}" font-family="{FONT}">',
               f"<metadata>{GENERATOR}</metadata>",
               f'<rect width="{self.w:.0f}" height="{self.h:.0f}" fill="white"/>']
        if self.suptitle_text:
            fs = self.suptitle_pt * PX_PER_PT
            for k, line in enumerate(self.suptitle_text.split("\n")):
                out.append(_text(self.w / 2, 0.15 * PX_PER_IN + fs * (0.9 + 1.25 * k), line, fs, "middle"))
        dashes = self.dashes()
        for n, ax in enumerate(self.axes):
            out += _draw_axes(ax, f"clip-@-{n}", dashes)
        out.append("</svg>\n")
        doc = "\n".join(out)
        # clip-path ids unique across figures (a page that inlines several SVGs shares one id
        # space) and the same for the same figure: a hash of the drawing
        return doc.replace("clip-@-", f"clip-{zlib.crc32(doc.encode()):08x}-")


def _pixels(ax: Axes, ln: Line) -> tuple[np.ndarray, np.ndarray]:
    """A line's drawable points in the pixel coordinates of its axes (finite ones only)."""
    x0, y0, w, h = ax.box
    xl, yl = ax.limits("x"), ax.limits("y")
    px = x0 + (ax.xscale.forward(ln.x) - xl[0]) / (xl[1] - xl[0]) * w
    py = y0 + h - (ax.yscale.forward(ln.y) - yl[0]) / (yl[1] - yl[0]) * h
    ok = np.isfinite(px) & np.isfinite(py)
    return px[ok], py[ok]


def covered(xa: np.ndarray, ya: np.ndarray, xb: np.ndarray, yb: np.ndarray, tol: float) -> float:
    """The share of line a's length, in columns of one pixel, where line b passes within tol
    pixels of it (lines with x going back and forth: 0, not judged)."""
    if len(xa) < 2 or len(xb) < 2 or np.any(np.diff(xa) < 0) or np.any(np.diff(xb) < 0):
        return 0.0
    cols = np.arange(float(xa[0]), float(xa[-1]) + 1.0, 1.0)
    near = (cols >= xb[0]) & (cols <= xb[-1]) & (np.abs(np.interp(cols, xa, ya) - np.interp(cols, xb, yb)) <= tol)
    return float(np.count_nonzero(near)) / len(cols)


_CONTROL = {c: None for c in range(32) if c not in (9, 10, 13)}   # not allowed in XML 1.0


def _text(x: float, y: float, s: str, fs: float, anchor: str = "start", rotate: bool = False) -> str:
    s = s.translate(_CONTROL)
    pos = f'transform="translate({x:.2f},{y:.2f}) rotate(-90)"' if rotate else f'x="{x:.2f}" y="{y:.2f}"'
    return f'<text {pos} font-size="{fs:.2f}" text-anchor="{anchor}">{escape(s)}</text>'


def _marks(ln: Line, to_px, ax: Axes, drawn: list) -> str:  # noqa: ANN001 (to_px: scale space to pixels)
    """A histogram's step outline or a scatter's hollow markers, as one stroked path."""
    stroke = f'fill="none" stroke="{ln.colour}"'
    if ln.kind == "cells":
        return _cells(ln, to_px, ax)
    if ln.kind == "bars":
        ux = ax.xscale.forward(ln.x)
        x_px, top = to_px(ux, ax.yscale.forward(np.r_[ln.y, 0.0]))
        base = top[-1] if math.isfinite(top[-1]) else ax.box[1] + ax.box[3]   # (log y: no 0)
        tops = np.where(np.isfinite(top[:-1]) & (ln.y > 0), top[:-1], base)
        d, up = "", False
        for a, b, t in zip(x_px[:-1].tolist(), x_px[1:].tolist(), tops.tolist()):
            if not (math.isfinite(a) and math.isfinite(b)):
                up = False
                continue
            d += (f"V{t:.2f}" if up else f"M{a:.2f} {base:.2f}V{t:.2f}") + f"H{b:.2f}"
            up = True
        d += f"V{base:.2f}" if up else ""
        drawn.append(((x_px[:-1] + x_px[1:]) / 2, top[:-1]))
        return f'<path d="{d}" {stroke} stroke-width="{ln.width * PX_PER_PT:.2f}"{_dash(ln, ln.dash)}/>'
    px, py = to_px(ax.xscale.forward(ln.x), ax.yscale.forward(ln.y))
    ok = np.isfinite(px) & np.isfinite(py)
    d = "".join(_marker(ln.marker, a, b, ln.width) for a, b in zip(px[ok].tolist(), py[ok].tolist()))
    drawn.append((px[ok], py[ok]))
    return f'<path d="{d}" {stroke} stroke-width="1"/>'


def _cells(ln: Line, to_px, ax: Axes) -> str:  # noqa: ANN001
    """A heat map's cells: one filled rectangle each (a thin white gap between them unless
    ln.width is 0), crossed ones with both diagonals."""
    px, _ = to_px(ax.xscale.forward(ln.x), np.zeros(len(ln.x)))
    _, py = to_px(np.zeros(len(ln.y)), ax.yscale.forward(ln.y))
    out, cross = [], []
    edge = f' stroke="white" stroke-width="{ln.width:g}"' if ln.width > 0 else ' stroke="none"'
    for i, row in enumerate(ln.fills or []):
        y0, y1 = sorted((float(py[i]), float(py[i + 1])))
        for j, colour in enumerate(row):
            x0, x1 = sorted((float(px[j]), float(px[j + 1])))
            if not all(math.isfinite(v) for v in (x0, x1, y0, y1)):
                continue
            if ln.width <= 0:   # no gap: overlap a little, or the viewer's antialiasing shows seams
                y0, y1 = y0 - 0.3, y1 + 0.3
            out.append(f'<rect x="{x0:.2f}" y="{y0:.2f}" width="{x1 - x0:.2f}" height="{y1 - y0:.2f}" '
                       f'fill="{colour}"{edge}/>')
            if ln.crossed is not None and ln.crossed[i, j]:
                cross.append(f"M{x0 + 2:.2f} {y0 + 2:.2f}L{x1 - 2:.2f} {y1 - 2:.2f}M{x0 + 2:.2f} {y1 - 2:.2f}"
                             f"L{x1 - 2:.2f} {y0 + 2:.2f}")
    if cross:
        out.append(f'<path d="{"".join(cross)}" stroke="black" stroke-width="1.2" fill="none"/>')
    return "".join(out)


VIRIDIS = ("#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58",
           "#b5de2b", "#fde725")   # matplotlib's viridis at tenths: light for large values


def colour_of(v: float, lo: float, hi: float, log: bool = True) -> str:
    """v's colour on VIRIDIS between lo and hi (clipped; log: in log10), grey when not finite."""
    if not math.isfinite(v) or (log and v <= 0):
        return "#bdbdbd"
    a, b, x = (math.log10(lo), math.log10(hi), math.log10(v)) if log else (lo, hi, v)
    f = 0.0 if b <= a else min(1.0, max(0.0, (x - a) / (b - a)))
    k = f * (len(VIRIDIS) - 1)
    i = min(int(k), len(VIRIDIS) - 2)
    c0, c1 = (tuple(int(c[n:n + 2], 16) for n in (1, 3, 5)) for c in (VIRIDIS[i], VIRIDIS[i + 1]))
    t = k - i
    return "#" + "".join(f"{round(p + (q - p) * t):02x}" for p, q in zip(c0, c1))


def _marker(kind: int, x: float, y: float, r: float) -> str:
    """The path of a hollow marker MARKERS[kind] of radius r px at (x, y); each shape around the
    ones before it, so that the points of several data sets at one place nest, all visible."""
    name = MARKERS[kind % len(MARKERS)]
    q = MARKER_REACH[name] * r
    if name in ("circle", "large circle"):
        return f"M{x - q:.2f} {y:.2f}a{q:g} {q:g} 0 1 0 {2 * q:g} 0a{q:g} {q:g} 0 1 0 {-2 * q:g} 0Z"
    if name == "square":
        return f"M{x - q:.2f} {y - q:.2f}h{2 * q:.2f}v{2 * q:.2f}h{-2 * q:.2f}Z"
    return f"M{x:.2f} {y - q:.2f}L{x + q:.2f} {y:.2f}L{x:.2f} {y + q:.2f}L{x - q:.2f} {y:.2f}Z"


def _edge_mark(x: float, y: float, colour: str, size: float) -> str:
    """A filled diamond on the left edge of an axes (a point the log x axis cannot show)."""
    q = size
    return (f'<path d="M{x:.2f} {y - q:.2f}L{x + q:.2f} {y:.2f}L{x:.2f} {y + q:.2f}L{x - q:.2f} {y:.2f}Z" '
            f'fill="{colour}" stroke="black" stroke-width="0.6" class="left-edge"/>')


def _dash(ln: Line, k: int) -> str:
    """The stroke-dasharray of pattern DASHES[k], in line widths (matplotlib's)."""
    pat = DASHES[k % len(DASHES)]
    if not pat:
        return ""
    u = ln.width * PX_PER_PT
    return ' stroke-dasharray="' + ",".join(f"{v * u:.2f}" for v in pat) + '"'


def _points(px: np.ndarray, py: np.ndarray) -> str:
    """"x,y x,y ..." to 0.01 px (one %-format over all: half the time of a format per point)."""
    xy = np.empty(2 * len(px))
    xy[0::2], xy[1::2] = px, py
    return ("%.2f,%.2f " * len(px) % tuple(xy.tolist()))[:-1]


def _draw_axes(ax: Axes, clip_id: str, dashes: dict[int, int]) -> list[str]:
    x0, y0, w, h = ax.box
    xl, yl = ax.limits("x"), ax.limits("y")

    def to_px(ux: np.ndarray, uy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x0 + (ux - xl[0]) / (xl[1] - xl[0]) * w, y0 + h - (uy - yl[0]) / (yl[1] - yl[0]) * h

    fs = ax.label_pt * PX_PER_PT
    out = [f'<clipPath id="{clip_id}"><rect x="{x0:.2f}" y="{y0:.2f}" width="{w:.2f}" height="{h:.2f}"/></clipPath>']
    # ticks, grid, tick labels
    room = int(w / X_TICK_PX) + 1
    while True:   # fewer ticks while the widest label would not fit between two of them
        xt = ax.xscale.ticks(ax.xscale.inverse(xl[0]), ax.xscale.inverse(xl[1]), room)
        at = np.sort(ax.xscale.forward(np.array([v for v, _ in xt], dtype=float))) / (xl[1] - xl[0]) * w
        wide = max((len(lab) for _, lab in xt), default=0) * CHAR_EM * fs
        if room <= 2 or len(xt) < 2 or wide + 0.6 * fs <= float(np.min(np.diff(at))):
            break
        room -= 1
    yt = ax.yscale.ticks(ax.yscale.inverse(yl[0]), ax.yscale.inverse(yl[1]), int(h / Y_TICK_PX) + 1)
    grid, marks, labels = [], [], []
    widest = 0.0
    for v, s in xt:
        u = float(ax.xscale.forward(np.array([v]))[0])
        if not (xl[0] - 1e-9 <= u <= xl[1] + 1e-9):
            continue
        px = x0 + (u - xl[0]) / (xl[1] - xl[0]) * w
        grid.append(f"M{px:.2f} {y0:.2f}V{y0 + h:.2f}")
        marks.append(f"M{px:.2f} {y0 + h:.2f}v3.5")
        if ax.show_xticklabels:
            labels.append(_text(px, y0 + h + 5.0 + 0.8 * fs, s, fs, "middle"))
    for v, s in yt:
        u = float(ax.yscale.forward(np.array([v]))[0])
        if not (yl[0] - 1e-9 <= u <= yl[1] + 1e-9):
            continue
        py = y0 + h - (u - yl[0]) / (yl[1] - yl[0]) * h
        grid.append(f"M{x0:.2f} {py:.2f}H{x0 + w:.2f}")
        marks.append(f"M{x0:.2f} {py:.2f}h-3.5")
        labels.append(_text(x0 - 6.0, py + 0.35 * fs, s, fs, "end"))
        widest = max(widest, len(s) * CHAR_EM * fs)
    out.append(f'<path d="{"".join(grid)}" stroke="#b0b0b0" stroke-opacity="0.3" stroke-width="0.8" fill="none"/>')
    # the lines, clipped to the box
    out.append(f'<g clip-path="url(#{clip_id})" fill="none" stroke-linejoin="round" stroke-linecap="round">')
    drawn: list[tuple[np.ndarray, np.ndarray]] = []
    for ln in ax.lines:
        if ln.kind != "line":
            out.append(_marks(ln, to_px, ax, drawn))
            continue
        px, py = to_px(ax.xscale.forward(ln.x), ax.yscale.forward(ln.y))
        ok = np.isfinite(px) & np.isfinite(py)
        # a gap (a value the scale cannot show) breaks the line
        breaks = np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1
        dash = _dash(ln, dashes.get(id(ln), ln.dash))
        for seg in np.split(np.arange(len(px)), breaks):
            if seg.size == 0 or not ok[seg[0]]:
                continue
            sx, sy = px[seg], py[seg]
            keep = m4_keep(sx, sy)
            sx, sy = sx[keep], sy[keep]
            drawn.append((sx, sy))
            out.append(f'<polyline points="{_points(sx, sy)}" stroke="{ln.colour}" '
                       f'stroke-width="{ln.width * PX_PER_PT:.2f}"{dash}/>')
    out.append("</g>")
    out.append(f'<path d="{"".join(marks)}" stroke="black" stroke-width="0.8" fill="none"/>')
    out.append(f'<rect x="{x0:.2f}" y="{y0:.2f}" width="{w:.2f}" height="{h:.2f}" fill="none" '
               f'stroke="black" stroke-width="0.8"/>')
    # over the frame: the points a log x axis cannot show, on its left edge; a marker that a later
    # one would cover (equal values: I_P(0) of every beta) is drawn larger, so they nest and
    # every colour shows
    base = 0.3 * fs
    at_edge = [(ln, to_px(np.zeros(int(at.sum())), ax.yscale.forward(ln.y[at]))[1])
               for ln in ax.lines for at in (ax.at_left_edge(ln),) if at.any()]
    for k, (ln, ey) in enumerate(at_edge):
        for y in ey.tolist():
            over = sum(int(np.any(np.abs(later - y) < 2 * base)) for _, later in at_edge[k + 1:])
            if y0 - 1 <= y <= y0 + h + 1:
                out.append(_edge_mark(x0, y, ln.colour, base * (1.0 + 0.6 * over)))
        drawn.append((np.full(len(ey), x0), ey))
    edge = bool(at_edge)
    out += labels
    if ax.title:
        out.append(_text(x0 + w / 2, y0 - 6.0, ax.title, ax.title_pt * PX_PER_PT, "middle"))
    if ax.xlabel and ax.show_xticklabels:
        out.append(_text(x0 + w / 2, y0 + h + 8.0 + 1.9 * fs, ax.xlabel, fs, "middle"))
    if ax.ylabel:
        out.append(_text(x0 - 10.0 - widest - 0.3 * fs, y0 + h / 2, ax.ylabel, fs, "middle", rotate=True))
    if ax.legend_pt is not None:
        out += _legend(ax, drawn, dashes, edge)
    return out


def _legend(ax: Axes, drawn: list[tuple[np.ndarray, np.ndarray]], dashes: dict[int, int],
            edge: bool) -> list[str]:
    """A framed legend in the corner of the axes that hides the fewest drawn points (edge: one
    more entry for the markers on the left edge)."""
    entries: list[Line | None] = [ln for ln in ax.lines if ln.label]
    if edge:
        entries.append(None)
    if not entries:
        return []
    x0, y0, w, h = ax.box
    fs = ax.legend_pt * PX_PER_PT
    row = 1.35 * fs
    words = [ln.label if ln is not None else ax.edge_label for ln in entries]
    bw = 2.6 * fs + max(len(t or "") for t in words) * CHAR_EM * fs + 0.8 * fs
    bh = row * len(entries) + 0.6 * fs
    pad = 6.0
    xs = {"left": x0 + pad, "center": x0 + (w - bw) / 2, "right": x0 + w - pad - bw}
    ys = {"upper": y0 + pad, "center": y0 + (h - bh) / 2, "lower": y0 + h - pad - bh}
    # matplotlib's order of preference among equally good places
    places = [("upper", "right"), ("upper", "left"), ("lower", "left"), ("lower", "right"), ("center", "right"),
              ("center", "left"), ("lower", "center"), ("upper", "center"), ("center", "center")]

    def hidden(c: tuple[float, float]) -> int:
        """How much of the lines the box at c would hide: their points in it, and the columns
        (every 2 px) where a line passes through it."""
        n = 0
        cols = np.arange(c[0], c[0] + bw, 2.0)
        for sx, sy in drawn:
            n += int(np.count_nonzero((sx >= c[0]) & (sx <= c[0] + bw) & (sy >= c[1]) & (sy <= c[1] + bh)))
            if len(sx) > 1 and np.all(np.diff(sx) >= 0):
                on = cols[(cols >= sx[0]) & (cols <= sx[-1])]
                yi = np.interp(on, sx, sy)
                n += int(np.count_nonzero((yi >= c[1]) & (yi <= c[1] + bh)))
        return n

    lx, ly = min(((xs[hx], ys[vy]) for vy, hx in places), key=hidden)   # the first of the least hidden
    out = [f'<rect x="{lx:.2f}" y="{ly:.2f}" width="{bw:.2f}" height="{bh:.2f}" rx="3" fill="white" '
           f'fill-opacity="0.8" stroke="#cccccc" stroke-width="0.8"/>']
    for k, (ln, text) in enumerate(zip(entries, words)):
        yk = ly + 0.3 * fs + row * (k + 0.5)
        if ln is None:
            out.append(_edge_mark(lx + 1.3 * fs, yk, "#808080", 0.3 * fs))
        elif ln.kind == "bars":
            out.append(f'<rect x="{lx + 0.7 * fs:.2f}" y="{yk - 0.35 * fs:.2f}" width="{1.2 * fs:.2f}" '
                       f'height="{0.7 * fs:.2f}" fill="none" stroke="{ln.colour}" '
                       f'stroke-width="{ln.width * PX_PER_PT:.2f}"{_dash(ln, ln.dash)}/>')
        elif ln.kind == "points":
            r = 0.4 * fs / MARKER_REACH[MARKERS[ln.marker % len(MARKERS)]]   # (within its row)
            out.append(f'<path d="{_marker(ln.marker, lx + 1.3 * fs, yk, r)}" fill="none" '
                       f'stroke="{ln.colour}" stroke-width="1"/>')
        else:
            out.append(f'<path d="M{lx + 0.5 * fs:.2f} {yk:.2f}h{1.6 * fs:.2f}" stroke="{ln.colour}" '
                       f'stroke-width="{ln.width * PX_PER_PT:.2f}"{_dash(ln, dashes.get(id(ln), ln.dash))} '
                       f'fill="none"/>')
        out.append(_text(lx + 2.6 * fs, yk + 0.35 * fs, text or "", fs, "start"))
    return out
