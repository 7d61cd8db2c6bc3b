"""`python -m harness design SCENARIO --for drive` (harness/tools/drive_design.py): on profile A its
gains track to ||q_tilde(T)|| <= 0.15 deg with at most 1 % saturated samples within 3 minutes,
its report shows the front and Theorem 2's rows, it is deterministic, each constraint is enforced
(a candidate that violates one is rejected, and the search's answer moves when one is removed),
and a campaign takes the gains file in [controller]."""
from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.execution.scenario import load_scenario
from harness.paper import sampled_loop as sl
from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT
from harness.tools import design, drive_design as dd

ROOT = Path(__file__).resolve().parents[1]
PROFILE_A = ROOT / "harness" / "scenarios" / "drive_20khz.json"


def problem(path: Path = PROFILE_A, **changes) -> dd.Problem:  # noqa: ANN003
    scen = load_scenario(path)
    inp = design.scenario_inputs(scen, DEFAULT_PLANT, DEFAULT_CONTROLLER)
    q_f = np.asarray(inp["trajectory"](inp["T"])[0], dtype=float)
    prob = dd.Problem(scen.to_dict(), scen.base_dir, inp["plant"], inp["controller"], q_f, str(DEFAULT_PLANT),
                      str(DEFAULT_CONTROLLER))
    for k, v in changes.items():
        setattr(prob, k, v)
    return prob


@pytest.fixture(scope="module")
def designed(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("design")
    t0 = time.perf_counter()
    rc = cli.main(["design", str(PROFILE_A), "--for", "drive", "-o", str(out / "gains.json")])
    wall = time.perf_counter() - t0
    assert rc == 0
    return {"out": out, "wall": wall, "gains": json.loads((out / "gains.json").read_text()),
            "scenario": json.loads((out / "designed.json").read_text())}


def run_summary(tmp: Path, scenario: dict, name: str) -> dict:
    spec = tmp / f"{name}.json"
    spec.write_text(json.dumps(scenario))
    assert cli.main(["run", str(spec), "-o", str(tmp / name), "--no-check", "--no-progress"]) == 0
    return json.loads((tmp / name / "summary.json").read_text())


def test_profile_a_design_tracks_within_the_budget(designed: dict, tmp_path: Path) -> None:
    assert designed["wall"] < 180.0
    assert set(designed["gains"]) == set(design.SCALED_GAINS)
    base = json.loads(PROFILE_A.read_text())
    assert designed["scenario"]["controller"] == designed["gains"]
    for k in ("T", "cases", "drive"):                      # the scenario as it is but beta and the gains
        assert designed["scenario"][k] == base[k], k
    s = run_summary(tmp_path, designed["scenario"], "designed")
    (case,) = s["cases"]
    assert case["extrema"]["q_tilde_norm_T_deg"] <= 0.15
    assert case["saturated_fraction"] <= 0.01
    assert not case["warnings"]


def test_profile_a_report_shows_the_front_and_theorem2(designed: dict) -> None:
    md = (designed["out"] / "design.md").read_text()
    assert "The front" in md and "![front](design_front.svg)" in md
    front = md.split("The front")[1].split("![front]")[0]
    assert front.count("\n| ") >= 3                       # a table of several runs
    assert "**These gains give up Theorem 2's guarantee.**" in md
    for g in ("gamma_I5", "gamma_s2", "gamma_e1"):       # rows of (35)-(37), held or failed
        assert f"| {g} |" in md.split("## Theorem 2's hypotheses")[1]
    svg = (designed["out"] / "design_front.svg").read_text()
    assert svg.startswith("<svg") and svg.count("<path") > 4


def test_the_chosen_design_meets_every_constraint(designed: dict) -> None:
    prob = problem()
    sc = designed["scenario"]
    c = prob.controller
    scales = {g: designed["gains"][names[0]] / c[names[0]] for g, names in dd.GROUPS.items()}
    lin = sl.linearise(prob.plant, {**c, **designed["gains"]}, sc["betas"][0], prob.q_f)
    assert prob.period <= 0.5 * sl.stability_limit(lin, 1)
    assert sl.encoder_kick(lin, 16) <= 4.8
    cand = dd.Candidate(sc["betas"][0], {g: dd.rounded(v) for g, v in scales.items()})
    assert prob.gains(cand) == designed["gains"]          # the file holds what was run


def test_search_is_deterministic() -> None:
    a = dd.search(problem(), max_runs=40)
    b = dd.search(problem(), max_runs=40)
    assert a.best is not None and b.best is not None
    assert (a.best.beta, a.best.scales, a.best.objective) == (b.best.beta, b.best.scales, b.best.objective)
    assert [c.key for c in a.seen] == [c.key for c in b.seen]


# ------------------------------------------------------------------ each constraint enforced

def judged(prob: dd.Problem, beta: float, scales: dict[str, float], run: bool = True) -> dd.Candidate:
    c = dd.Candidate(beta, scales)
    dd.judge_cheap(prob, c)
    if run and not c.reason:
        dd.run_candidate(prob, c)
    return c


def test_stability_margin_is_enforced() -> None:
    # gains x 0.1 at beta 2: the loop's limit with the delay is 544 us, 10.9 x the period
    x01 = {"I": 0.1, "s": 0.1, "e": 0.1}
    ok = judged(problem(), 2.0, x01, run=False)
    assert not ok.reason and ok.limit >= 2 * 5e-5
    assert "loop's limit" in judged(problem(margin=0.05), 2.0, x01, run=False).reason   # 50 us > 0.05 x 544 us
    # the paper's gains (their kick aside): the period is 10 x the limit, rejected before any run
    paper = judged(problem(kick_fraction=math.inf), 2.0, {"I": 1.0, "s": 1.0, "e": 1.0}, run=False)
    assert paper.reason.startswith("period") and not paper.ran


def test_encoder_kick_is_enforced() -> None:
    sc = {"I": 0.005623, "s": 0.1334, "e": 0.03162}
    ok = judged(problem(), 5.196, sc, run=False)
    assert not ok.reason and 0.09 * 48 < ok.kick <= 0.1 * 48
    bad = judged(problem(kick_fraction=0.09), 5.196, sc, run=False)
    assert bad.reason.startswith("encoder kick") and not bad.ran


def test_saturation_is_enforced() -> None:
    sc = {"I": 0.003162, "s": 0.1, "e": 0.01}             # a front point with 0.92 % saturated samples
    ok = judged(problem(), 6.0, sc)
    assert ok.admissible and 0.005 < ok.saturated <= 0.01
    bad = judged(problem(max_saturated=0.005), 6.0, sc)
    assert bad.ran and bad.reason.startswith("saturated fraction") and not bad.admissible


def test_without_the_kick_constraint_the_search_breaks_it() -> None:
    """The constraint binds: the design with it is at 0.1 u_max; without it the best run kicks harder."""
    grid = {"betas": (2.0,), "scales": (1.0, 0.1, 0.01), "max_runs": 60}   # the whole grid in the budget
    free = dd.search(problem(kick_fraction=math.inf), **grid)
    held = dd.search(problem(), **grid)
    assert free.best is not None and held.best is not None
    assert held.best.kick <= 4.8 < free.best.kick
    assert free.best.objective < held.best.objective


def test_design_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["design", str(PROFILE_A), "--for", "drive", "-o", str(tmp_path / "g.json"),
                     "--max-runs", "0"]) == 2
    assert "--max-runs" in capsys.readouterr().err


# -------------------------------------------------------------------------------- campaigns

def test_campaign_takes_the_gains_file(designed: dict, tmp_path: Path) -> None:
    from harness.campaign import run as campaign_run, spec as spec_mod
    params = {"plant": campaign_run.fmu_parameters(str(DEFAULT_PLANT), "plant"),
              "controller": campaign_run.fmu_parameters(str(DEFAULT_CONTROLLER), "controller")}
    (tmp_path / "gains.json").write_text(json.dumps(designed["gains"]))
    raw = {"base": str(PROFILE_A), "samples": 2, "betas": designed["scenario"]["betas"], "coupling": "gauss-seidel",
           "controller": {"design": "gains.json", "gamma_s1": {"relative": 0.1}},
           "drive": {"u_max_V": {"uniform": [24, 48]}}}
    sp = spec_mod.parse(raw, "spec", tmp_path, params)
    d = sp.scenario(sp.sample_values()[0], sp.betas[0])
    assert {k: v for k, v in d["controller"].items() if k != "gamma_s1"} == \
        {k: v for k, v in designed["gains"].items() if k != "gamma_s1"}
    g = designed["gains"]["gamma_s1"]
    assert [dm for dm in sp.dims if dm.key == "gamma_s1"][0].lo == pytest.approx(0.9 * g)   # relative to the design's
    for bad, words in (({"design": "missing.json"}, "not a readable gains file"),
                       ({"design": 3}, "expected the path"),
                       ({"design": "beta.json"}, "cannot be set here")):
        (tmp_path / "beta.json").write_text(json.dumps({"beta": 3.0}))
        with pytest.raises(spec_mod.CampaignError, match=words):
            spec_mod.parse({**raw, "controller": bad}, "spec", tmp_path, params)


def test_map_of_the_designed_gains_predicts_the_observed_boundary(designed: dict, tmp_path: Path) -> None:
    """The map of profile A's design: at its beta and at beta 10, the predicted
    boundary is within one cell of the first period whose runs are not stable."""
    from harness.tools import stability_map as sm
    beta = designed["scenario"]["betas"][0]
    periods = [float(f"{h:.4g}") for h in np.geomspace(2e-4, 2e-2, 12)]
    assert cli.main(["map", str(PROFILE_A), "-o", str(tmp_path), "--gains", str(designed["out"] / "gains.json"),
                     "--betas", str(beta), "10", "--T", "2", "--periods", *map(str, periods)]) == 0
    with open(tmp_path / "map.csv") as f:
        cells = [sm.Cell(float(r["period_s"]), float(r["beta"]), r["verdict"], float(r["max_q_tilde_late_deg"]),
                         float(r["q_tilde_T_deg"]), None) for r in csv.DictReader(f)]
    data = {**json.loads(PROFILE_A.read_text()), "controller": designed["gains"]}
    for b, hp, _ in sm.predicted_boundaries(data, None, [beta, 10.0], str(DEFAULT_PLANT), str(DEFAULT_CONTROLLER)):
        obs = sm.observed_boundary(cells, b)
        assert obs is not None and periods[0] < obs             # the boundary is inside the grid
        assert abs(sm.grid_index(periods, hp) - sm.grid_index(periods, obs * (1 - 1e-12))) <= 1, (b, hp, obs)
