"""The SVG figure writer (harness/output/svg.py): what a line keeps of its points, where the
points land, the scales, ticks and legend, and well-formed, deterministic files."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from harness.output import svg

NS = {"s": "http://www.w3.org/2000/svg"}


def _polylines(doc: str) -> list[np.ndarray]:
    root = ET.fromstring(doc)
    out = []
    for pl in root.iter("{http://www.w3.org/2000/svg}polyline"):
        pts = [tuple(map(float, p.split(","))) for p in pl.get("points").split()]
        out.append(np.array(pts))
    return out


def _to_data(ax: svg.Axes, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates back to scale space, from the axes' box and limits."""
    x0, y0, w, h = ax.box
    (xa, xb), (ya, yb) = ax.limits("x"), ax.limits("y")
    return xa + (pts[:, 0] - x0) / w * (xb - xa), ya + (y0 + h - pts[:, 1]) / h * (yb - ya)


def test_m4_keeps_each_columns_first_last_lowest_and_highest_point() -> None:
    rng = np.random.default_rng(7)
    x = np.sort(rng.uniform(0.0, 300.0, 20_000))
    y = np.cumsum(rng.normal(size=x.size))
    keep = svg.m4_keep(x, y)
    assert keep[0] == 0 and keep[-1] == x.size - 1 and np.all(np.diff(keep) > 0)
    assert keep.size <= 4 * 600 and keep.size < x.size / 5
    col = np.floor(x * svg.COLUMNS_PER_PX).astype(int)
    for c in np.unique(col)[::37]:
        inc = col == c
        kept = np.zeros(x.size, bool)
        kept[keep] = True
        assert y[inc & kept].max() == y[inc].max() and y[inc & kept].min() == y[inc].min()
        idx = np.flatnonzero(inc)
        assert kept[idx[0]] and kept[idx[-1]]
    # drawn right to left: the same reduction, mirrored; back and forth: every point
    back = svg.m4_keep(x[::-1], y[::-1])
    assert np.array_equal(np.sort(x.size - 1 - back), keep)
    zigzag = np.r_[x, x[::-1]]
    assert svg.m4_keep(zigzag, np.r_[y, y]).size == zigzag.size


def test_a_one_row_transient_is_drawn_and_every_point_lands_on_the_curve() -> None:
    n = 4000                         # about ten rows a pixel
    t = np.linspace(0.0, 1.0, n + 1)
    y = np.sin(2 * np.pi * t)
    y[1234] = 40.0                   # one row far above the rest
    fig = svg.Figure(5, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.plot(t, y)
    (pts,) = _polylines(fig.svg())
    assert len(pts) < n / 2
    ux, uy = _to_data(ax, pts)
    i = np.round(ux * n).astype(int)  # the row of each drawn point (0.01 px = 0.1 row)
    assert 1234 in i and 0 in i and n in i
    px_per_unit = ax.box[3] / (ax.limits("y")[1] - ax.limits("y")[0])
    assert np.max(np.abs(y[i] - uy)) * px_per_unit <= 0.006   # on the data, to the file's 0.01 px


def test_autoscale_covers_the_data_with_a_five_percent_margin() -> None:
    fig = svg.Figure(5, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.plot([0.0, 2.0], [1.0, 3.0])
    assert ax.limits("x") == pytest.approx((-0.1, 2.1)) and ax.limits("y") == pytest.approx((0.9, 3.1))
    ax.ylim = (0.0, 10.0)
    assert ax.limits("y") == (0.0, 10.0)


def test_log_axes_break_a_line_at_values_they_cannot_show() -> None:
    fig = svg.Figure(5, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.set_yscale("log")
    ax.plot(np.arange(6.0), [1.0, 10.0, 0.0, -1.0, 100.0, 1000.0])
    lines = _polylines(fig.svg())
    assert [len(p) for p in lines] == [2, 2]
    assert ax.limits("y") == pytest.approx((-0.15, 3.15))


def test_the_symlog_scale_is_linear_inside_linthresh_and_a_decade_a_unit_beyond() -> None:
    sc = svg.scale("symlog", linthresh=10.0)
    v = np.array([-1e4, -10.0, -5.0, 0.0, 5.0, 10.0, 100.0, 1e4])
    assert sc.forward(v) == pytest.approx([-4.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 4.0])
    grid = np.linspace(-1e5, 1e5, 20001)
    assert np.all(np.diff(sc.forward(grid)) > 0)
    for u in (-3.5, -0.25, 0.0, 0.7, 2.0):
        assert sc.forward(np.array([sc.inverse(u)]))[0] == pytest.approx(u)


def test_linear_ticks_and_labels() -> None:
    assert svg.linear_ticks(0.0, 5.0, 9) == ([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], 1.0)
    ticks, step = svg.linear_ticks(-52.0, 83.0, 6)   # (7 would take steps of 20)
    assert step == 25.0 and ticks == [-50.0, -25.0, 0.0, 25.0, 50.0, 75.0]
    assert [svg.linear_label(v, 25.0) for v in ticks] == ["-50", "-25", "0", "25", "50", "75"]
    assert svg.linear_label(0.25, 0.25) == "0.25" and svg.linear_label(7.5, 2.5) == "7.5"
    assert svg.linear_label(-0.015, 0.005) == "-0.015"
    assert svg.linear_label(3e-7, 1e-7) == "3\u00d710\u207b\u2077" and svg.linear_label(2e5, 1e5) == "2\u00d710\u2075"
    assert svg.linear_label(1e-18, 0.5) == "0.0" and svg.linear_label(-1e-20, 1e-7) == "0"   # rounding noise


def test_every_tick_label_is_inside_its_axis_and_the_upper_axes_of_a_shared_column_have_none() -> None:
    fig = svg.Figure(6, 5)
    axs = fig.subplots(2, 1, sharex=True)[:, 0]
    axs[0].plot([0.0, 1.0], [0.0, 1.0])
    axs[1].plot([0.5, 3.0], [5.0, -5.0])
    doc = fig.svg()
    assert axs[0].limits("x") == axs[1].limits("x")
    root = ET.fromstring(doc)
    texts = [(float(t.get("x")), float(t.get("y")), t.text) for t in root.iter("{http://www.w3.org/2000/svg}text")
             if t.get("x") is not None]
    below = lambda ax, y: ax.box[1] + ax.box[3] < y < ax.box[1] + ax.box[3] + 30  # noqa: E731
    assert not [t for t in texts if below(axs[0], t[1])]     # no x labels under the upper axes
    xlabels = [t for t in texts if below(axs[1], t[1])]
    assert [t[2] for t in xlabels] == ["0.0", "0.5", "1.0", "1.5", "2.0", "2.5", "3.0"]
    x0, _, w, _ = axs[1].box
    assert all(x0 - 0.01 <= t[0] <= x0 + w + 0.01 for t in xlabels)


def test_the_legend_goes_where_it_hides_no_line() -> None:
    fig = svg.Figure(5, 3)
    ax = fig.subplots(1, 1)[0, 0]
    t = np.linspace(0.0, 1.0, 200)
    ax.plot(t, 1.0 - 0.0 * t, label="top")      # along the upper edge
    ax.plot(t, t * 0.0 + 0.0, label="bottom")   # along the lower edge
    ax.legend()
    root = ET.fromstring(fig.svg())
    rects = [r for r in root.iter("{http://www.w3.org/2000/svg}rect") if r.get("rx") == "3"]
    assert len(rects) == 1
    y = float(rects[0].get("y")) + float(rects[0].get("height")) / 2
    x0, y0, w, h = ax.box
    assert abs(y - (y0 + h / 2)) < 2.0   # the middle: the upper and lower places are taken
    labels = [t.text for t in root.iter("{http://www.w3.org/2000/svg}text")]
    assert "top" in labels and "bottom" in labels


def test_text_is_escaped_and_the_file_is_deterministic() -> None:
    def draw() -> str:
        fig = svg.Figure(4, 3)
        ax = fig.subplots(1, 1)[0, 0]
        ax.plot([1.0, 2.0], [3.0, 4.0], label="a < b & c", dashed=True)
        ax.legend()
        ax.title = "<title>"
        fig.suptitle("x & y\nsecond line")
        return fig.svg()

    doc = draw()
    root = ET.fromstring(doc)
    texts = [t.text for t in root.iter("{http://www.w3.org/2000/svg}text")]
    assert "a < b & c" in texts and "<title>" in texts and "second line" in texts
    assert doc == draw()
    assert all(pl.get("stroke-dasharray") for pl in root.iter("{http://www.w3.org/2000/svg}polyline"))


def test_an_empty_axes_and_a_constant_line_still_draw() -> None:
    fig = svg.Figure(4, 3)
    a, b = fig.subplots(1, 2)[0]
    b.plot([0.0, 1.0], [2.0, 2.0])
    ET.fromstring(fig.svg())
    lo, hi = b.limits("y")
    assert lo < 2.0 < hi and math.isfinite(lo) and a.limits("y") == (0.0, 1.0)


def test_labels_as_powers_have_the_digits_their_step_needs() -> None:
    ticks, step = svg.linear_ticks(1.0e7, 1.02e7, 5)
    labels = [svg.linear_label(v, step) for v in ticks]
    assert len(set(labels)) == len(labels) and labels[0] == "1.000\u00d710\u2077"
    assert svg.linear_label(1.025e-4, 2.5e-6) == "1.025\u00d710\u207b\u2074"
    assert svg.linear_label(1.075e-4, 2.5e-6) == "1.075\u00d710\u207b\u2074"


def _labels(doc: str) -> list[str]:
    return [t.text for t in ET.fromstring(doc).iter("{http://www.w3.org/2000/svg}text")]


def test_a_log_axis_within_a_narrow_range_still_gets_labels() -> None:
    fig = svg.Figure(5, 3)
    a, b = fig.subplots(1, 2)[0]
    a.set_yscale("log")
    a.plot([0.0, 1.0], [31.0, 47.0])
    b.set_yscale("symlog", linthresh=1.0)
    b.plot([0.0, 1.0], [-4.4e4, -3.1e4])
    fig.svg()
    for ax in (a, b):
        lo, hi = (ax.yscale.inverse(u) for u in ax.limits("y"))
        assert len(ax.yscale.ticks(lo, hi, 7)) >= 2


def test_extreme_and_degenerate_input_still_gives_a_well_formed_figure() -> None:
    fig = svg.Figure(8, 6)
    axs = fig.subplots(2, 3)
    axs[0, 0].set_yscale("log")
    axs[0, 0].plot([0.0, 1.0, 2.0], [1e-20, 1e300, np.nan])       # near the float limit
    axs[0, 1].set_yscale("symlog", linthresh=1.0)
    axs[0, 1].plot([0.0, 1.0], [0.0, 1e300])
    axs[0, 2].set_yscale("log")
    axs[0, 2].hist(np.r_[np.linspace(1.0, 5.0, 50), np.nan], bins=10, label="with a NaN")   # log y: no 0
    axs[1, 0].plot([0.0, 1.0], [1.0, 2.0])
    axs[1, 0].xlim = (3.0, 3.0)                                     # empty limits: ignored
    axs[1, 1].plot([np.nan, np.nan], [np.nan, np.nan], label="nothing")
    axs[1, 1].legend()
    axs[1, 2].plot([0.0, 1.0], [0.0, 1.0], label="ctrl \x01 char")
    axs[1, 2].legend()
    doc = fig.svg()
    ET.fromstring(doc)
    assert "nan" not in doc and "inf" not in doc


def test_clip_ids_differ_between_figures_of_the_same_title() -> None:
    def ids(y: float) -> set[str]:
        fig = svg.Figure(4, 3)
        fig.subplots(1, 1)[0, 0].plot([0.0, 1.0], [0.0, y])
        fig.suptitle("same")
        return {e.get("id") for e in ET.fromstring(fig.svg()).iter("{http://www.w3.org/2000/svg}clipPath")}

    assert ids(1.0).isdisjoint(ids(2.0)) and ids(1.0) == ids(1.0)


def test_long_x_labels_get_fewer_ticks_rather_than_overlapping() -> None:
    fig = svg.Figure(4, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.plot([1.0e7, 3.3e7], [0.0, 1.0])   # "1.0x10^7" ... "3.0x10^7": 9 would not fit
    root = ET.fromstring(fig.svg())
    x0, y0, w, h = ax.box
    below = sorted((float(t.get("x")), t.text) for t in root.iter("{http://www.w3.org/2000/svg}text")
                   if t.get("y") is not None and y0 + h < float(t.get("y")) < y0 + h + 30)
    assert len(below) >= 2
    fs = 10.0 * svg.PX_PER_PT
    for (xa, la), (xb, lb) in zip(below, below[1:]):
        assert xb - xa >= (len(la) + len(lb)) / 2 * svg.CHAR_EM * fs   # no overlap, by the width estimate


# ------------------------------------------------------------------ what a reader can always see

def _styles(doc: str) -> tuple[list[tuple[str, str | None, np.ndarray]], list[tuple[str, str | None]]]:
    """(polylines as (stroke, dasharray, points), legend line samples as (stroke, dasharray))."""
    root = ET.fromstring(doc)
    lines = [(pl.get("stroke"), pl.get("stroke-dasharray"),
              np.array([tuple(map(float, p.split(","))) for p in pl.get("points").split()]))
             for pl in root.iter("{http://www.w3.org/2000/svg}polyline")]
    legend = [(p.get("stroke"), p.get("stroke-dasharray")) for p in root.iter("{http://www.w3.org/2000/svg}path")
              if p.get("d", "").count("h") == 1 and p.get("d", "").startswith("M") and p.get("stroke") != "black"
              and "V" not in p.get("d", "")]
    return lines, legend


def test_a_line_lying_on_an_earlier_one_gets_a_dash_and_so_does_its_legend_entry() -> None:
    fig = svg.Figure(6, 3)
    ax = fig.subplots(1, 1)[0, 0]
    t = np.linspace(0.0, 5.0, 500)
    y = 4 * t * np.exp(-2 * t)
    ax.plot(t, y, label="q_d_dot1")
    ax.plot(t, y.copy(), label="q_d_dot2")       # the same curve (the trajectory's two joints)
    ax.plot(t, y + 0.3, label="apart")           # well apart: stays solid
    ax.legend()
    lines, legend = _styles(fig.svg())
    (c1, d1, _), (c2, d2, _), (c3, d3, _) = lines
    assert d1 is None and d2 is not None and d3 is None
    assert legend == [(c1, None), (c2, d2), (c3, None)]
    # a dashed line on a dashed one gets another pattern
    fig = svg.Figure(6, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.plot(t, y, dashed=True)
    ax.plot(t, y, dashed=True)
    (_, d1, _), (_, d2, _) = _styles(fig.svg())[0]
    assert d1 and d2 and d1 != d2


def test_a_restyle_in_an_axes_without_legend_reaches_the_legend_of_another() -> None:
    fig = svg.Figure(6, 5)
    a, b = fig.subplots(2, 1, sharex=True)[:, 0]
    t = np.linspace(0.0, 1.0, 300)
    a.plot(t, t, label="run 1")
    a.plot(t, 1 - t, label="run 2")
    b.plot(t, t ** 2)
    b.plot(t, t ** 2)                            # run 2 lies on run 1 in the lower axes only
    a.legend()
    lines, legend = _styles(fig.svg())
    assert [d is None for _, d, _ in lines] == [True, False, True, False]
    assert legend[0][1] is None and legend[1][1] == lines[3][1]


def test_a_point_the_log_time_axis_cannot_show_is_a_marker_on_its_left_edge() -> None:
    fig = svg.Figure(6, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=10.0)
    t = np.array([0.0, 1e-6, 1e-5, 1e-3, 1.0])
    ax.plot(t, [-5e7, -3485.0, -100.0, 5.0, 2.0], label="beta = 10")
    ax.plot(t, [-5e7, -50.0, -10.0, 1.0, 2.0], label="beta = 2")     # the same u_P(0)
    ax.edge_label = "t = 0 (on the left edge)"
    ax.legend()
    doc = fig.svg()
    root = ET.fromstring(doc)
    marks = [p for p in root.iter("{http://www.w3.org/2000/svg}path") if p.get("class") == "left-edge"]
    assert len(marks) == 3   # one per line, and one in the legend
    x0, y0, w, h = ax.box
    ya, yb = ax.limits("y")
    assert ya < ax.yscale.forward(np.array([-5e7]))[0]    # the autoscale covers u_P(0)
    for p, colour in zip(marks[:2], svg.COLOURS):
        xs, ys = zip(*[tuple(map(float, q.split())) for q in p.get("d")[1:-1].replace("L", "M").split("M")])
        cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
        assert cx == pytest.approx(x0, abs=0.01) and p.get("fill") == colour
        assert ya + (y0 + h - cy) / h * (yb - ya) == pytest.approx(ax.yscale.forward(np.array([-5e7]))[0], abs=1e-3)
    sizes = [max(map(float, p.get("d")[1:-1].replace("L", " ").split()[1::2])) for p in marks[:2]]   # lowest y
    assert sizes[0] > sizes[1]   # equal values nest: the first line's marker around the second's
    assert "t = 0 (on the left edge)" in [t.text for t in root.iter("{http://www.w3.org/2000/svg}text")]


def test_overlapping_histograms_and_scatters_mix_no_colours() -> None:
    fig = svg.Figure(8, 3)
    a, b = fig.subplots(1, 2)[0]
    v = np.random.default_rng(1).normal(size=200)
    h1 = a.hist(v, 20, label="beta = 2")
    h2 = a.hist(v, 20, label="beta = 10")        # the same values: the outlines lie on each other
    s1 = b.scatter(v[:20], v[20:40], label="beta = 2")
    s2 = b.scatter(v[:20], v[20:40], label="beta = 10")
    a.legend()
    b.legend()
    doc = fig.svg()
    root = ET.fromstring(doc)
    assert (h1.dash, h2.dash) == (0, 1) and svg.DASH_NAMES[h2.dash] == "dashed"
    assert (s1.marker, s2.marker) == (0, 1)
    data = [p for p in root.iter("{http://www.w3.org/2000/svg}path") if p.get("stroke") in svg.COLOURS[:4]]
    assert data and all(p.get("fill") == "none" for p in data)                  # outlines, hollow markers
    assert "fill-opacity" not in doc.replace('fill-opacity="0.8" stroke="#cccccc"', "")   # (the legend frame)
    bars = [p for p in data if "H" in p.get("d") and "a" not in p.get("d") and p.get("d").count("V") > 5]
    assert len(bars) == 2 and bars[0].get("stroke-dasharray") is None and bars[1].get("stroke-dasharray")
    legend_boxes = [r for r in root.iter("{http://www.w3.org/2000/svg}rect") if r.get("stroke") in svg.COLOURS[:2]]
    assert [r.get("fill") for r in legend_boxes] == ["none", "none"] and legend_boxes[1].get("stroke-dasharray")
    circles = [p for p in data if "a" in p.get("d")]
    squares = [p for p in data if "h" in p.get("d") and "a" not in p.get("d") and "V" not in p.get("d")]
    assert circles and squares and circles[0].get("stroke") != squares[0].get("stroke")


def test_plain_numbers_between_2s_and_5s_not_a_lone_power() -> None:
    labels = [lab for _, lab in svg.LogScale().ticks(4.0, 25.0, 9)]
    assert labels == ["5", "10", "20"]
    assert [lab for _, lab in svg.LogScale().ticks(1e-3, 1e2, 9)][:2] == ["10\u207b\u00b3", "10\u207b\u00b2"]


def test_m4_and_the_log_indices_are_numpys_unique_of_their_points() -> None:
    """m4_keep and observers.log_indices dedupe their sorted indices by hand (numpy's unique
    imports numpy.ma): the same arrays as np.unique, on random lines and step counts."""
    from harness.observe import observers
    rng = np.random.default_rng(3)
    for n in (5, 17, 300, 5000):
        x = np.cumsum(rng.exponential(1.0, n) * rng.integers(0, 2, n))   # repeated x: shared columns
        y = rng.standard_normal(n)
        keep = svg.m4_keep(x / max(float(x[-1]), 1.0) * 50.0, y)
        col = np.floor(x / max(float(x[-1]), 1.0) * 50.0 * svg.COLUMNS_PER_PX).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
        ends = np.r_[starts[1:], n] - 1
        order = np.lexsort((y, col))
        want = np.unique(np.concatenate([starts, ends, order[starts], order[ends]]))
        assert keep.dtype == want.dtype and np.array_equal(keep, want)
    for n, per in ((1, 10), (7, 3), (1000, 20), (10**6, 100), (123457, 7)):
        got = observers.log_indices(n, per)
        m = int(math.ceil(math.log10(n) * per)) + 1 if n > 1 else 1
        want = np.unique(np.round(np.logspace(0.0, math.log10(n), m)).astype(np.int64))
        assert got.dtype == want.dtype and np.array_equal(got, want)


def test_drawing_a_figure_imports_neither_numpy_ma_nor_urllib() -> None:
    """numpy.ma (what np.unique imports) and urllib.request (what xml.sax.saxutils imports) cost
    20-30 ms and 15-20 ms in each process that draws: a figure needs neither."""
    import subprocess
    import sys
    from pathlib import Path
    code = ("import sys; from harness.output import svg\n"
            "fig = svg.Figure(4, 3); ax = fig.subplots(1, 1)[0, 0]\n"
            "import numpy as np; x = np.linspace(0, 1, 5000); ax.plot(x, np.sin(40 * x), label='a & b'); ax.legend()\n"
            "fig.svg(); print(sorted(m for m in ('numpy.ma', 'urllib.request') if m in sys.modules))")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
