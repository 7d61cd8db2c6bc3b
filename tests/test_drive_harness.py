"""The harness on a drive (a scenario's "drive" table): the explicit schemes at the drive's sample
period with the controller reading the sensors, the C kernel against the Python reference loop
bitwise, the drive's metrics against a count over every sample, the warnings, the refusals."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness.coupling.limits import h_limit, h_limit_delayed, h_limit_jacobi
from harness.execution import case as case_run
from harness.execution import planning, scenario
from harness.system import errors, layout, paths
from harness.system.plan import CasePlan

ROOT = Path(__file__).resolve().parents[1]
PROFILE_A = ROOT / "harness" / "scenarios" / "drive_20khz.json"
SCALED = {f"{n}{i + 1}": 0.1 * v for n, vals in (("gamma_s", [63.0, 15.0, 85.0, 210.0]),
                                                 ("gamma_e", [3.4, 0.11, 12.0, 3.1, 150.0]),
                                                 ("gamma_I", [1.7, 1.3e-3, 7.6e-3, 2.5e-2, 0.39]))
          for i, v in enumerate(vals)}


def profile(**changes) -> dict:
    d = json.loads(PROFILE_A.read_text())
    for k, v in changes.items():
        if k == "drive":
            d["drive"] = {**d["drive"], **v}
        else:
            d[k] = v
    return d


def plan_of(tmp_path: Path, d: dict, loop: str = "c", fmi: int = 2, coupling: str | None = None) -> CasePlan:
    plant, controller = paths.DEFAULT_FMUS[fmi]
    (plan,) = planning.make_plans(scenario.from_dict(d), tmp_path, plant, controller, coupling=coupling, loop=loop)
    return plan


def blocks_of(plan: CasePlan):
    blocks = []
    try:
        sim = case_run.simulate(plan, block_hook=lambda k0, b, f: blocks.append((k0, b, f)))
        return blocks, sim
    except errors.MasterError as exc:
        return blocks, exc


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("gains,noise", [("paper", 0.0), ("scaled", 0.0), ("scaled", 0.01)])
@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
def test_c_kernel_equals_python_loop_on_a_drive(tmp_path: Path, fmi: int, gains: str, noise: float,
                                                coupling: str) -> None:
    """Two blocks (BLOCK = 8192 samples) and the final point: the same bytes in every buffer."""
    d = profile(T=0.5, drive={"current_noise_A": noise})
    if gains == "scaled":
        d["controller"] = SCALED
    runs = [blocks_of(plan_of(tmp_path, d, loop, fmi, coupling)) for loop in ("python", "c")]
    (bp, sp), (bc, sc) = runs
    assert len(bp) == len(bc) == 2
    for (k0p, xp, fp), (k0c, xc, fc) in zip(bp, bc):
        assert k0p == k0c and fp == fc
        assert xp.tobytes() == xc.tobytes(), f"block at k0 = {k0p} differs"
    assert sp.rows.tobytes() == sc.rows.tobytes()
    for k in ("extrema", "saturated_fraction", "u_P_rms_V", "max_q_tilde_late_deg"):
        assert sp.summary[k] == sc.summary[k], k


def test_the_controller_reads_the_sensors(tmp_path: Path) -> None:
    blocks, sim = blocks_of(plan_of(tmp_path, profile(T=0.05)))
    lay = layout.DRIVE_LAYOUT
    ix = lay.index
    dq = 2 * math.pi / 2 ** 16
    rows = np.concatenate([b for _, b, _ in blocks])
    for i in (1, 2):
        q, q_m = rows[:, ix[f"q[{i}]"]], rows[:, ix[f"q_m[{i}]"]]
        assert np.array_equal(q_m, dq * np.floor(q / dq + 0.5))   # the encoder, by hand
        noise = rows[:, ix[f"I_m[{i}]"]] - rows[:, ix[f"I_P[{i}]"]]
        assert 0.005 < noise.std() < 0.015                          # sigma = 10 mA
    # the recorded rows keep the true angle: ||q_tilde|| is the true tracking error
    col = layout.COL
    e = sim.rows[:, [col["q[1]"], col["q[2]"]]] - sim.rows[:, [col["q_d[1]"], col["q_d[2]"]]]
    assert np.array_equal(np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2), sim.rows[:, col["q_tilde_norm"]])
    assert sim.summary["h"] == 5e-5 and sim.summary["n_steps"] == 1000


def test_metrics_count_every_sample(tmp_path: Path) -> None:
    blocks, sim = blocks_of(plan_of(tmp_path, profile(T=0.3)))
    ix = layout.DRIVE_LAYOUT.index
    rows = np.concatenate([b for _, b, _ in blocks])
    t = np.arange(len(rows)) * 5e-5
    u = rows[:, [ix["u_P[1]"], ix["u_P[2]"]]][t > 0.1]
    assert sim.summary["saturated_fraction"] == np.mean(np.any(np.abs(u) >= 48.0, axis=1))
    assert sim.summary["u_P_rms_V"] == pytest.approx(math.sqrt(np.mean(u * u)), rel=1e-12)
    e = rows[:, [ix["q[1]"], ix["q[2]"]]] - rows[:, [ix["q_d[1]"], ix["q_d[2]"]]]
    late = np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)[t >= 0.15]
    assert sim.summary["max_q_tilde_late_deg"] == math.degrees(late.max())
    assert sim.summary["saturated_fraction"] > 0.9   # the paper's gains chatter at the limit


def test_noise_seed(tmp_path: Path) -> None:
    a, b, c = (case_run.simulate(plan_of(tmp_path, profile(T=0.02, drive={"noise_seed": s}))) for s in (1, 1, 2))
    assert a.rows.tobytes() == b.rows.tobytes()
    assert a.rows.tobytes() != c.rows.tobytes()


def test_period_above_h_lim_warns_with_the_controllers_words(tmp_path: Path) -> None:
    plan = plan_of(tmp_path, profile(T=0.01))
    assert plan.h == 5e-5 and plan.h > plan.h_lim
    assert any(f"{plan.h / plan.h_lim:.3g} x the stability limit" in w for w in plan.warnings)
    assert any("the controller FMU" in w and "h_lim_hat = 4.08541e-06 s" in w for w in plan.warnings)
    # a one-sample delay makes the Gauss-Seidel loop Jacobi's: h_lim of the true plant, halved
    L, R, g = [6.24e-3] * 2, [2.4] * 2, plan.gamma_I
    assert plan.h_lim == h_limit_jacobi(L, R, g)
    assert 0.49 < plan.h_lim / h_limit(L, R, g) < 0.51
    assert h_limit_delayed(L, R, g, 2) < plan.h_lim


def test_without_a_limit_the_loop_diverges_after_the_warning(tmp_path: Path) -> None:
    _, exc = blocks_of(plan_of(tmp_path, profile(drive={"u_max_V": 0})))
    assert isinstance(exc, errors.DivergenceError)
    msg = str(exc)
    t = float(msg.split("diverged at t = ")[1].split(" s")[0])
    assert t < 1e-3
    assert "h_lim_hat" in msg   # the controller's own warning travels with the failure


def test_profile_a(tmp_path: Path) -> None:
    """The paper's gains chatter at the limit (the controller warns); gains x 0.1 track."""
    paper = case_run.simulate(plan_of(tmp_path, profile()))
    assert paper.summary["saturated_fraction"] > 0.9
    assert any("h_lim_hat" in w for w in paper.summary["warnings"])
    sim = case_run.simulate(plan_of(tmp_path, {**profile(), "controller": SCALED}))
    assert sim.summary["extrema"]["q_tilde_norm_T_deg"] <= 0.15
    assert sim.summary["saturated_fraction"] <= 0.01
    assert not sim.summary["warnings"]


def test_newton_refuses_a_sampled_drive(tmp_path: Path) -> None:
    with pytest.raises(errors.InputError, match="sampled drive"):
        plan_of(tmp_path, profile(T=0.01), coupling="newton")
    # without a sample period the drive's sensors and limit run under Newton too
    d = profile(T=0.002)
    del d["drive"]["sample_period_s"]
    assert plan_of(tmp_path, d, coupling="newton").coupling == "newton"


@pytest.mark.parametrize("bad,words", [
    ({"sample_rate": 1}, "unknown key"), ({"encoder_bits": 16.5}, "integer"), ({"delay_samples": 2}, "0 or 1"),
    ({"u_max_V": -1}, ">= 0"), ({"sample_period_s": 0}, "> 0"), ({"encoder_bits": 60}, "at most 52")])
def test_bad_drive_tables(bad: dict, words: str) -> None:
    with pytest.raises(scenario.ScenarioError, match=words):
        scenario.from_dict({"drive": bad})
    with pytest.raises(scenario.ScenarioError, match="drive.u_max_V"):
        scenario.from_dict({"plant": {"u_max": 3.0}})


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_cli_refusals_are_one_line(tmp_path: Path) -> None:
    r = run_cli("run", str(PROFILE_A), "--coupling", "newton", "-o", str(tmp_path / "n"), "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "sampled drive" in r.stderr
    strict = tmp_path / "strict.json"
    strict.write_text(json.dumps({**profile(T=0.01), "controller": {"strict_step": 1}}))
    r = run_cli("run", str(strict), "-o", str(tmp_path / "s"), "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "strict_step" in r.stderr and "h_lim_hat" in r.stderr


def drive_results(tmp_path: Path, d: dict):
    from harness.cli import main as cli_main
    from harness.output.results import read_results
    f = tmp_path / "scen.json"
    f.write_text(json.dumps(d))
    out = tmp_path / "out"
    assert cli_main(["run", str(f), "-o", str(out), "--no-check", "--no-progress", "-j", "1"]) == 0
    return out, read_results(out)


def test_checks_on_a_drive_use_the_reference_loop_and_catch_a_mutant(tmp_path: Path) -> None:
    from harness.output.results import read_results
    from harness.paper.checks import run_checks
    out, res = drive_results(tmp_path, {**profile(T=0.3), "controller": SCALED})
    checks = {c.name: c for c in run_checks(res)}
    mono = checks["monolithic agreement"]
    assert mono.passed and "same sampled loop with the same drive" in mono.detail
    assert mono.table[0]["reference"].startswith("reference loop on the drive")
    assert mono.table[0]["relative"] < 1e-6    # round-off apart: the same loop
    for name in ("bound (40)", "Corollary 1", "Theorem 2 hypotheses (35)-(38)"):
        assert checks[name].detail.startswith("on a drive (a sample period of 5e-05 s, a 48 V limit"), name
        assert "a 16-bit encoder, 0.01 A current noise, a one-sample delay" in checks[name].detail
    assert not checks["monolithic agreement, electrical"].applicable
    # a mutant: the folder claims an 8-bit encoder (2.8 deg counts) for the run of a 16-bit one
    s = json.loads((out / "summary.json").read_text())
    s["cases"][0]["drive"]["encoder_bits"] = 8
    (out / "summary.json").write_text(json.dumps(s))
    mono = {c.name: c for c in run_checks(read_results(out))}["monolithic agreement"]
    assert not mono.passed and mono.table[0]["relative"] > 0.01


def test_report_says_the_gains_are_not_implementable(tmp_path: Path) -> None:
    from harness.cli import finish
    out, _ = drive_results(tmp_path, profile(T=0.3))
    finish(out, 1)
    text = (out / "report.md").read_text()
    assert "## On the drive" in text and "these gains are not implementable on this drive" in text
    assert "FMU warning: `[controller_0] Warning" in text and "h_lim_hat" in text
    assert (out / "drive_caption_beta2.svg").is_file()
    (tmp_path / "scaled").mkdir()
    ok, _ = drive_results(tmp_path / "scaled", {**profile(T=0.3), "controller": SCALED})
    finish(ok, 1)
    text = (ok / "report.md").read_text()
    assert "not implementable" not in text and "the sampled loop is stable at this period" in text


# ---------------------------------------------------------------- campaigns with a [drive] table

CAMPAIGN = '''base = "scaled.json"
samples = 3
seed = 3
betas = [2]
T = 0.15
coupling = "gauss-seidel"
[drive]
u_max_V = { uniform = [24, 300] }
encoder_bits = { uniform = [12, 20] }
current_noise_A = 0.005
[worst_case]
max_evals = 0
'''


def test_a_campaign_samples_the_drive(tmp_path: Path) -> None:
    import csv
    spec = tmp_path / "spec.toml"
    spec.write_text(CAMPAIGN)
    (tmp_path / "scaled.json").write_text(json.dumps({**profile(), "controller": SCALED}))
    r = run_cli("campaign", str(spec), "-o", str(tmp_path / "out"), "--workers", "1", "--no-progress", "--no-analysis")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "out" / "samples.csv", newline="") as f:
        got = list(csv.DictReader(f))
    assert len(got) == 3 and all(g["status"] == "ok" for g in got)
    for col in ("drive.u_max_V", "drive.encoder_bits", "saturated_fraction", "u_P_rms_V", "max_q_tilde_late_deg"):
        assert col in got[0], col
    # a row is the single run of that sample: the counts as run (rounded), the drive's metrics
    g = got[1]
    bits = float(g["drive.encoder_bits"])
    assert bits == int(bits) and 12 <= bits <= 20
    d = {**profile(T=0.15), "controller": SCALED, "cases": [{"name": "sample", "q_tilde0_deg": [0, 0]}]}  # [case]'s default
    d["drive"].update({"u_max_V": float(g["drive.u_max_V"]), "encoder_bits": int(bits), "current_noise_A": 0.005})
    sim = case_run.simulate(plan_of(tmp_path, d))
    assert float(g["saturated_fraction"]) == sim.summary["saturated_fraction"]
    assert float(g["max_q_tilde_late_deg"]) == sim.summary["max_q_tilde_late_deg"]
    assert float(g["q_tilde_T_deg"]) == sim.summary["extrema"]["q_tilde_norm_T_deg"]


@pytest.mark.parametrize("change,words", [
    (("coupling = \"gauss-seidel\"", "coupling = \"newton\""), "sampled drive"),
    (("current_noise_A = 0.005", "resolution = 3"), "unknown key"),
    (("encoder_bits = { uniform = [12, 20] }", "encoder_bits = { uniform = [12, 70] }"), "at most 52")])
def test_a_bad_drive_table_in_a_campaign_is_one_line(tmp_path: Path, change: tuple[str, str], words: str) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_text(CAMPAIGN.replace(*change))
    (tmp_path / "scaled.json").write_text(json.dumps({**profile(), "controller": SCALED}))
    r = run_cli("campaign", str(spec), "-o", str(tmp_path / "out"), "--workers", "1", "--no-progress")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and words in r.stderr, r.stderr


# ---------------------------------------------------------------- gains for a drive: design --for drive
# (the search itself: tests/test_drive_design.py)


def test_h_lim_hat_of_scaled_gains_is_the_fmus(tmp_path: Path, make_fmu) -> None:  # noqa: ANN001
    from harness.tools import design
    scen = scenario.load_scenario(PROFILE_A)
    inputs = design.scenario_inputs(scen, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER)
    c, s = inputs["controller"], 0.2
    gains = {g: s * c[g] for g in design.SCALED_GAINS}
    f = make_fmu("controller")
    f.setup_experiment(0.0)
    f.set({**gains, "delay_samples": 1.0})
    f.enter_initialization_mode()
    f.exit_initialization_mode()
    assert f.get(["h_lim_hat"])[0] == pytest.approx(design.h_lim_hat(c, 2.0, 1, s), rel=1e-12)
    r = run_cli("design", "-o", str(tmp_path / "g.json"), "--for", "drive")   # the paper's scenario: no drive
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "drive.sample_period_s" in r.stderr
