"""Figure helpers: the plain-text log-axis labels."""
from __future__ import annotations

from harness.output.plots import in_report_order, Plot, power_label


def test_power_labels_are_plain_text_powers_of_ten() -> None:
    assert power_label(1e-6) == "10\u207b\u2076"
    assert power_label(-1000.0) == "-10\u00b3"
    assert power_label(1.0) == "10\u2070" and power_label(10.0) == "10\u00b9"
    assert power_label(0.0) == "0"
    assert power_label(2.0) == "" and power_label(float("nan")) == ""


def test_plots_come_in_the_reports_order() -> None:
    got = in_report_order([Plot("i", "", "", "inputs"), Plot("b", "", "", "bound"), Plot("t", "", "", "trajectory"),
                           Plot("q", "", "", "q_tilde")])
    assert [p.file for p in got] == ["t", "q", "b", "i"]
