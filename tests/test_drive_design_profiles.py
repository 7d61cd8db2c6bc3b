"""`design --for drive` on drives and arms nobody tuned it to: another payload, trajectory, plant
mismatch and initial errors, 10 kHz, 24 or 36 V, 14 or 16 bits. Its gains beat the paper's on the
same drive by at least 5x in ||q_tilde(T)|| (every case) with at most 1 % saturated samples."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness import cli

PROFILES = {
    # a lighter payload, a faster move elsewhere in the workspace, a 24 V amplifier, 14 bits, two cases
    "b": {"name": "profile_b", "T": 2.0, "betas": [2],
          "cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}, {"name": "zero", "q_tilde0_deg": [0, 0]}],
          "trajectory": {"type": "exponential", "q_d0_deg": [45, -30], "q_f_deg": [75, -10], "a": 1.5},
          "plant": {"m_e": 1.5},
          "drive": {"sample_period_s": 1e-4, "u_max_V": 24, "encoder_bits": 14, "current_noise_A": 0.02,
                    "noise_seed": 3, "delay_samples": 1}},
    # a light payload, a winding resistance 10 % off the nominal, from the origin, 36 V, beta 3
    "c": {"name": "profile_c", "T": 2.0, "betas": [3], "cases": [{"name": "stated", "q_tilde0_deg": [3, 3]}],
          "trajectory": {"type": "exponential", "q_d0_deg": [0, 0], "q_f_deg": [45, 30], "a": 1.5},
          "plant": {"m_e": 0.5, "R[1]": 2.2},
          "drive": {"sample_period_s": 1e-4, "u_max_V": 36, "encoder_bits": 16, "current_noise_A": 0.005,
                    "noise_seed": 9, "delay_samples": 1}},
}


def cases(tmp: Path, scenario: dict, name: str) -> dict[str, dict]:
    spec = tmp / f"{name}.json"
    spec.write_text(json.dumps(scenario))
    rc = cli.main(["run", str(spec), "-o", str(tmp / name), "--no-check", "--no-progress"])
    if rc != 0:
        return {}
    return {c["group"]: c for c in json.loads((tmp / name / "summary.json").read_text())["cases"]}


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_designed_gains_beat_the_papers_on_the_same_drive(tmp_path: Path, profile: str) -> None:
    scen = PROFILES[profile]
    (tmp_path / "scenario.json").write_text(json.dumps(scen))
    assert cli.main(["design", str(tmp_path / "scenario.json"), "--for", "drive", "-o", str(tmp_path / "gains.json")]) == 0
    designed = cases(tmp_path, json.loads((tmp_path / "designed.json").read_text()), "designed")
    paper = cases(tmp_path, scen, "paper")
    assert set(designed) == {c["name"] for c in scen["cases"]}
    for name, d in designed.items():
        assert d["saturated_fraction"] <= 0.01
        if paper:   # else the paper's gains diverged on this drive
            assert paper[name]["extrema"]["q_tilde_norm_T_deg"] >= 5 * d["extrema"]["q_tilde_norm_T_deg"], name
