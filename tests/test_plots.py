"""Figure helpers: the plain-text log-axis labels and ticks, the report's order."""
from __future__ import annotations

from harness.output.plots import in_report_order, Plot
from harness.output.svg import power_label, power_ticks


def test_power_labels_are_plain_text_powers_of_ten() -> None:
    assert power_label(1e-6) == "10\u207b\u2076"
    assert power_label(-1000.0) == "-10\u00b3"
    assert power_label(1.0) == "10\u2070" and power_label(10.0) == "10\u00b9"
    assert power_label(0.0) == "0"
    assert power_label(float("nan")) == ""
    # the 2 and 5 between the powers (an axis within a decade): plain, or times a power of ten
    assert power_label(2.0) == "2" and power_label(-0.05) == "-0.05" and power_label(500.0) == "500"
    assert power_label(5e6) == "5\u00d710\u2076" and power_label(-2e-4) == "-2\u00d710\u207b\u2074"


def test_plots_come_in_the_reports_order() -> None:
    got = in_report_order([Plot("i", "", "", "inputs"), Plot("b", "", "", "bound"), Plot("t", "", "", "trajectory"),
                           Plot("q", "", "", "q_tilde")])
    assert [p.file for p in got] == ["t", "q", "b", "i"]


def test_power_ticks_keep_every_sth_decade_and_zero() -> None:
    assert power_ticks(1e-3, 1e2) == [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0]
    got = power_ticks(1e-10, 10.0, max_ticks=6)  # 12 decades: every other one
    assert got == [1e-10, 1e-8, 1e-6, 1e-4, 1e-2, 1.0]
    sym = power_ticks(-2e8, 2e8, linthresh=10.0)  # 0 and +-10^1 .. +-10^8: 17, every 2nd decade
    assert sym == [-1e8, -1e6, -1e4, -1e2, 0.0, 1e2, 1e4, 1e6, 1e8]
    assert power_ticks(0.4, 3.0, linthresh=1.0) == [0.5, 1.0, 2.0]
    assert power_ticks(-3e7, 3e7, linthresh=10.0, max_ticks=9) == [-1e6, -1e4, -1e2, 0.0, 1e2, 1e4, 1e6]
    assert len(power_ticks(1e-300, 1e300)) <= 9
    # within a decade: 2 and 5 times the powers as well
    assert power_ticks(1.5, 8.0) == [2.0, 5.0]
    assert power_ticks(0.8, 30.0) == [1.0, 10.0]   # two powers: enough
    assert power_ticks(-0.5, 8.0, linthresh=1.0) == [-0.5, 0.0, 0.5, 1.0, 2.0, 5.0]
    assert power_ticks(-6e6, -1.5e6, linthresh=10.0) == [-5e6, -2e6]


# ------------------------------------------------------------------ the figures of a short run

import xml.etree.ElementTree as ET  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import figures  # noqa: E402
from harness import cli  # noqa: E402
from harness.output.plots import T0_LABEL, make_plots  # noqa: E402
from harness.output.results import read_results  # noqa: E402


@pytest.fixture(scope="module")
def drawn(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("figs") / "res"
    assert cli.main(["paper", "--T", "0.05", "--betas", "2,10", "--cases", "caption,zero", "--coupling", "newton",
                     "--no-check", "--no-progress", "-o", str(out)]) == 0
    make_plots(read_results(out), out, None, ("trajectory", "q_tilde", "inputs"))
    return out


def test_every_line_of_every_figure_is_visible_and_so_is_each_legend_entry(drawn: Path) -> None:
    files = sorted(drawn.glob("*.svg"))
    assert len(files) == 5
    for f in files:
        figures.assert_every_line_visible(f.read_text())
    # Fig. 3: q_d_dot1 = q_d_dot2 (both joints move 20 deg with the same a): the second is dashed
    (upper, lower) = figures.axes_lines((drawn / "fig3_trajectory.svg").read_text())
    assert [d is None for _, d, _ in lower] == [True, False] and all(d is None for _, d, _ in upper)


def test_the_inputs_figures_show_the_t0_sample_on_the_left_edge(drawn: Path) -> None:
    res = read_results(drawn)
    for g, cases in res.groups().items():
        root = ET.fromstring((drawn / f"inputs_{g}.svg").read_bytes())
        marks = [p for p in root.iter(figures.SVG + "path") if p.get("class") == "left-edge"]
        assert len(marks) == 4 * len(cases) + 1     # each line of the four axes, and the legend's
        texts = [t.text for t in root.iter(figures.SVG + "text")]
        assert T0_LABEL in texts and any("t = 0" in (t or "") for t in texts[:3])
        assert all(c.data["t"][0] == 0.0 for c in cases)
