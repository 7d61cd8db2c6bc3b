"""`python -m harness map` (harness/tools/stability_map.py) and the linearised sampled-data loop
(harness/paper/sampled_loop.py): the predicted boundary equals h_lim where the current loop
dominates (the paper's gains), lands in the observed boundary's grid cell with a one-sample
delay, and misses it when the model leaves the delay out; a cell's verdict is what `harness run`
of that cell gives; the 12 x 6 default grid takes less than 2 minutes; the SVG heat map."""
from __future__ import annotations

import csv
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.coupling.limits import h_limit, h_limit_jacobi
from harness.output import svg
from harness.paper import sampled_loop as sl
from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT
from harness.tools import stability_map as sm
from harness.tools.design import fmu_start_values

ROOT = Path(__file__).resolve().parents[1]
PROFILE_A = ROOT / "harness" / "scenarios" / "drive_20khz.json"
SHORT = {"name": "short", "T": 0.05, "betas": [2], "cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}]}
DELAYED = {**SHORT, "drive": {"delay_samples": 1}}
P, C = fmu_start_values(DEFAULT_PLANT), fmu_start_values(DEFAULT_CONTROLLER)
L, R = [P["L[1]"], P["L[2]"]], [P["R[1]"], P["R[2]"]]
Q_F = np.radians([80.0, -25.0])


def predicted(data: dict, betas: list[float], model_delay: bool = True) -> list[tuple[float, float, float]]:
    return sm.predicted_boundaries(data, None, betas, str(DEFAULT_PLANT), str(DEFAULT_CONTROLLER), model_delay)


def cell(data: dict, h: float, beta: float = 2.0, T: float | None = None) -> sm.Cell:
    return sm.run_cell(data, None, h, beta, T or data["T"], str(DEFAULT_PLANT), str(DEFAULT_CONTROLLER))


@pytest.mark.parametrize("beta", [2.0, 4.0, 10.0])
def test_without_a_drive_the_prediction_is_h_lim(beta: float) -> None:
    ((_, hp, hl),) = predicted(SHORT, [beta])
    lin = sl.linearise(P, C, beta, Q_F)
    assert hl == h_limit(L, R, lin.gamma_I)
    assert abs(hp / hl - 1) < 0.02
    ((_, hp1, hl1),) = predicted(DELAYED, [beta])
    assert hl1 == h_limit_jacobi(L, R, lin.gamma_I)
    assert abs(hp1 / hl1 - 1) < 0.02


def test_one_sample_delay_halves_the_limit_as_the_runs_show() -> None:
    lin = sl.linearise(P, C, 2.0, Q_F)
    h = h_limit(L, R, lin.gamma_I)
    assert cell(DELAYED, 0.5 * h).verdict == "stable"
    assert cell(DELAYED, 0.51 * h).verdict == "diverged"
    ((_, hp, _),) = predicted(DELAYED, [2.0])
    assert 0.5 * h < hp < 0.51 * h


def observed_vs_predicted(data: dict, periods: list[float], betas: list[float], model_delay: bool = True) -> list[int]:
    cells = [cell(data, p, b) for b in betas for p in periods]
    return [abs(sm.grid_index(periods, hp) - sm.grid_index(periods, sm.observed_boundary(cells, b) * (1 - 1e-12)))
            for b, hp, _ in predicted(data, betas, model_delay)]


def test_with_a_delay_the_prediction_is_within_one_cell_of_the_runs() -> None:
    assert max(observed_vs_predicted(DELAYED, list(sm.PERIODS), [2.0, 4.0, 10.0])) <= 1


def test_a_prediction_without_the_delay_state_fails() -> None:
    """The seam: the same loop with the delay state left out predicts twice the limit, several
    cells of a finer grid away from where the runs diverge."""
    periods = [float(h) for h in np.geomspace(1e-6, 1e-4, 25)]
    assert observed_vs_predicted(DELAYED, periods, [2.0])[0] <= 1
    assert observed_vs_predicted(DELAYED, periods, [2.0], model_delay=False)[0] > 1


def read_cells(path: Path) -> dict[tuple[float, float], dict]:
    with open(path) as f:
        return {(float(r["period_s"]), float(r["beta"])): r for r in csv.DictReader(f)}


def test_cells_equal_a_harness_run_of_the_cell(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    a = json.loads(PROFILE_A.read_text())
    unlimited = {**a, "drive": {**a["drive"], "u_max_V": 0}}
    (tmp_path / "unlimited.json").write_text(json.dumps(unlimited))
    rows = {}
    for name, src in (("a", PROFILE_A), ("unlimited", tmp_path / "unlimited.json")):
        assert cli.main(["map", str(src), "-o", str(tmp_path / name), "--periods", "2e-6", "5e-5", "--betas", "2",
                         "--T", "0.2"]) == 0
        rows[name] = read_cells(tmp_path / name / "map.csv")
    verdicts = {(n, k[0]): r["verdict"] for n, rs in rows.items() for k, r in rs.items()}
    # the paper's gains ask for more than 48 V even where their loop is stable (2 us): the noise
    # times gamma_I alone is several volts
    assert verdicts == {("a", 2e-6): "saturated", ("a", 5e-5): "saturated", ("unlimited", 2e-6): "stable",
                        ("unlimited", 5e-5): "diverged"}
    for (name, h), data in ((("a", 5e-5), a), (("unlimited", 2e-6), unlimited), (("unlimited", 5e-5), unlimited)):
        spec = tmp_path / f"cell_{name}_{h:g}.json"
        spec.write_text(json.dumps(sm.cell_scenario(data, h, 2.0, 0.2)))
        rc = cli.main(["run", str(spec), "-o", str(tmp_path / spec.stem), "--no-check", "--no-progress"])
        row = rows[name][(h, 2.0)]
        if row["verdict"] == "diverged":
            assert rc == 1 and "run failed" in capsys.readouterr().err
            continue
        assert rc == 0
        (s,) = json.loads((tmp_path / spec.stem / "summary.json").read_text())["cases"]
        assert repr(s["max_q_tilde_late_deg"]) == row["max_q_tilde_late_deg"]
        assert (repr(s["saturated_fraction"]) if s["saturated_fraction"] is not None else "") == row["saturated_fraction"]
        assert ((s["saturated_fraction"] or 0.0) > sm.SATURATED_UNSTABLE) == (row["verdict"] == "saturated")


def test_default_grid_within_two_minutes_and_its_files(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    assert cli.main(["map", str(PROFILE_A), "-o", str(tmp_path)]) == 0
    assert time.perf_counter() - t0 < 120.0
    cells = read_cells(tmp_path / "map.csv")
    assert len(cells) == 72 and {k[0] for k in cells} == set(sm.PERIODS) and {k[1] for k in cells} == set(sm.BETAS)
    text = (tmp_path / "map.svg").read_text()
    assert text.count("<rect") >= 72 and "predicted (linearised loop)" in text
    md = (tmp_path / "map.md").read_text()
    assert md.count("\n| ") >= 6 + 6 and "predicted limit [s]" in md
    # the paper's gains on the 20 kHz drive: every cell from 4.3e-5 s on is unstable
    assert all(r["verdict"] != "stable" for (h, _), r in cells.items() if h >= 4e-5)


def test_map_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["map", str(PROFILE_A), "-o", str(tmp_path), "--periods", "-1e-6"]) == 2
    assert "--periods" in capsys.readouterr().err
    (tmp_path / "g.json").write_text("[1, 2]")
    assert cli.main(["map", str(PROFILE_A), "-o", str(tmp_path), "--gains", str(tmp_path / "g.json")]) == 2
    assert "gains" in capsys.readouterr().err


# ------------------------------------------------------------------------------ the heat map

def test_heatmap_draws_every_cell_and_crosses_the_marked() -> None:
    fig = svg.Figure(4, 3)
    ax = fig.subplots(1, 1)[0, 0]
    ax.set_xscale("log")
    fills = [[svg.colour_of(v, 1.0, 100.0) for v in row] for row in ([1.0, 10.0, 100.0], [math.nan, 1e3, 0.5])]
    ax.heatmap([1e-6, 1e-5, 1e-4, 1e-3], [0.0, 1.0, 2.0], fills, [[False, True, False], [False, False, True]])
    text = fig.svg()
    rects = re.findall(r'<rect x="[^"]+" y="[^"]+" width="[^"]+" height="[^"]+" fill="(#[0-9a-f]{6})" stroke="white"',
                       text)
    assert rects == [c for row in fills for c in row]
    assert fills[0] == [svg.VIRIDIS[0], svg.colour_of(10.0, 1.0, 100.0), svg.VIRIDIS[-1]]
    assert fills[1][0] == "#bdbdbd" and fills[1][1] == svg.VIRIDIS[-1] and fills[1][2] == svg.VIRIDIS[0]   # clipped
    cross = re.findall(r'<path d="([^"]+)" stroke="black" stroke-width="1.2"', text)
    assert len(cross) == 1 and cross[0].count("M") == 4      # two cells, two strokes each
    with pytest.raises(ValueError):
        ax.heatmap([0, 1], [0, 1], [["#000000", "#000000"]])
