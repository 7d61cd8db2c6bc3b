"""`python -m harness design` (harness/tools/design.py): its gains satisfy (35)-(38) under every reading,
keep Section IV's where they hold, are the smallest (at margin 0), make a scenario's
"controller" table as they are, and a run with them passes `check --require-guarantee`
(the paper's gains do not)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import markdown
from harness import cli
from harness.paper import theorem2
from harness.tools import design
from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT
from harness.execution.scenario import PAPER_SCENARIO, from_dict, load_scenario

SHORT = {
    "name": "short", "T": 1.2, "betas": [2, 3],
    "cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}, {"name": "zero", "q_tilde0_deg": [0, 0]}],
    "trajectory": {"type": "exponential", "q_d0_deg": [60, -45], "q_f_deg": [70, -35], "a": 8.0},
}


@pytest.fixture(scope="module")
def paper_inputs() -> dict:
    return design.scenario_inputs(load_scenario(PAPER_SCENARIO), DEFAULT_PLANT, DEFAULT_CONTROLLER)


def test_design_writes_a_controller_table_that_satisfies_every_reading(tmp_path: Path, paper_inputs: dict,
                                                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "sub" / "gains.json"
    assert cli.main(["design", "-o", str(out)]) == 0
    gains = json.loads(out.read_text())
    assert list(gains) == list(theorem2.GAINS)
    from_dict({**SHORT, "controller": gains})            # a scenario's controller table as it is
    rows = design.check_design(paper_inputs, gains)
    assert rows and all(r["holds"] for r in rows)
    given = design.check_design(paper_inputs, {})
    holds = {g: all(r["holds"] for r in given if r["gain"] == g) for g in theorem2.GAINS}
    for g, v in gains.items():                            # Section IV's values kept where they hold
        was = theorem2.gain_value(paper_inputs["controller"], g)
        assert (v == was) == holds[g], g
    assert {g for g, ok in holds.items() if not ok} == {"gamma_I4", "gamma_I5", "rho_l"}
    assert "gamma_I5" in capsys.readouterr().out


def test_at_margin_zero_each_changed_gain_is_the_smallest(paper_inputs: dict) -> None:
    gains, given_rows = design.design_gains(paper_inputs, 0.0)
    need = theorem2.required_max(given_rows)
    changed = [g for g in gains if gains[g] != theorem2.gain_value(paper_inputs["controller"], g)]
    assert changed
    assert all(r["holds"] for r in design.check_design(paper_inputs, gains))
    for g in changed:
        assert gains[g] == need[g]
        lower = {**gains, g: gains[g] * (1 - 1e-9)}
        assert not all(r["holds"] for r in design.check_design(paper_inputs, lower)), g
    with10 = design.design_gains(paper_inputs, 0.1)[0]
    assert all(with10[g] == pytest.approx(1.1 * need[g], rel=1e-12) for g in changed)


def _run(tmp: Path, scenario: dict, name: str) -> Path:
    spec = tmp / f"{name}.json"
    spec.write_text(json.dumps(scenario))
    out = tmp / name
    assert cli.main(["run", str(spec), "-o", str(out), "--no-check", "--no-progress", "--coupling", "newton"]) == 0
    return out


def test_require_guarantee_exits_0_with_the_design_and_1_with_the_papers(tmp_path: Path) -> None:
    inputs = design.scenario_inputs(from_dict(SHORT), DEFAULT_PLANT, DEFAULT_CONTROLLER)
    gains, _ = design.design_gains(inputs)
    paper = _run(tmp_path, SHORT, "paper")
    ours = _run(tmp_path, {**SHORT, "controller": gains}, "designed")
    # report: the checks, checks.json and report.md, and the exit status
    assert cli.main(["report", str(paper), "--require-guarantee"]) == 1   # the hypotheses fail
    assert cli.main(["report", str(ours), "--require-guarantee"]) == 0    # every check passes
    doc = json.loads((ours / "checks.json").read_text())
    hyp = next(c for c in doc["checks"] if c["name"] == "Theorem 2 hypotheses (35)-(38)")
    assert hyp["holds"] is True and hyp["holds_every_reading"] is True and doc["guaranteed"] is True
    assert {r["gain"] for r in hyp["rows"]} == set(theorem2.GAINS)
    assert all({"eq", "gain", "value", "required", "holds", "reading"} <= set(r) for r in hyp["rows"])
    assert "guaranteed by Theorem 2" in (ours / "report.md").read_text()
    rep = (paper / "report.md").read_text()   # with --require-guarantee the hypotheses decide: FAIL
    assert "**FAIL**: " in rep and "| Theorem 2 hypotheses (35)-(38) | **FAIL** |" in rep
    assert cli.main(["report", str(paper)]) == 0   # without, they do not: NOT GUARANTEED
    rep = (paper / "report.md").read_text()
    assert "PASS (observed, not guaranteed)" in rep and "**not guaranteed**" in rep and "FAIL" not in rep
    assert "| Theorem 2 hypotheses (35)-(38) | **NOT GUARANTEED** |" in rep
    doc = json.loads((paper / "checks.json").read_text())
    assert doc["observed_pass"] is True and doc["guaranteed"] is False   # so `check` alone exits 0
    bound_row = next(c for c in doc["checks"] if c["name"] == "bound (40)")
    assert bound_row["detail"].startswith("observed on these runs, not guaranteed")
    assert np.isfinite([r["required"] for r in hyp["rows"]]).all()
    # every report's tables are tables: the run reports' and the comparison of the two designs
    from harness.output.results import read_results
    for rep in (paper / "report.md", ours / "report.md"):
        markdown.assert_tables_well_formed(rep.read_text(), at_least=5)
    text = design.comparison_md(read_results(paper), read_results(ours), gains, design.MARGIN)
    tabs = markdown.assert_tables_well_formed(text, at_least=3)
    assert "max \\|\\|q_tilde\\|\\| given [deg]" in tabs[2][0]
