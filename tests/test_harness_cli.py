"""The harness command line: exit status 0/1/2, one clear line for bad input, the check
command with stand-in checks (passing and failing), and the report."""
from __future__ import annotations

import json
import os
import re
import shutil
import sys
import types
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import markdown
from harness import cli
from harness.system import paths
from harness.output.results import read_results

SHORT = ["--T", "0.003", "--betas", "2", "--cases", "caption", "--no-progress"]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# -------------------------------------------------------------------------------- stand-in checks

@dataclass
class FakeCheck:
    name: str
    passed: bool
    detail: str
    table: list | None = None
    curves: dict = field(default_factory=dict)


def fake_checks(monkeypatch, passed: bool, with_bound: bool = False) -> types.ModuleType:
    mod = types.ModuleType("harness.paper.checks")

    def run_checks(results, workers=1):  # noqa: ANN001
        rows = [{"case": c.name, "beta": c.beta, "eps_q": 12.5, "V0": 0.1, "delta_beta": 0.02} for c in results.cases]
        curves = {"bound": {c.name: np.full(len(c.data["t"]), 1.0) for c in results.cases}} if with_bound else {}
        return [FakeCheck("preconditions (39)", True, "beta >= 2 and ||q_tilde|| | |u_P| fine",
                          [{"beta": 2.0, "holds": True, "max |x| [V]": "a | b"}]),
                FakeCheck("bound (40)", passed, "delta serves every beta", rows, curves)]

    mod.run_checks = run_checks
    monkeypatch.setitem(sys.modules, "harness.paper.checks", mod)
    return mod


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "res"
    assert cli.main(["paper", *SHORT, "--betas", "2,4", "--no-check", "-o", str(out)]) == 0
    return out


# ------------------------------------------------------------------------------------------ help

def test_help_explains_commands_and_exit_status(capsys):
    rc, out, _ = run(capsys, "--help")
    assert rc == 0
    for word in ("paper", "run", "check", "main", "exit status", "h_lim", "--help"):
        assert word in out
    rc, out, _ = run(capsys, "run", "--help")
    assert rc == 0 and "--allow-unstable-step" in out and "--plant" in out


COMMANDS = ("paper", "main", "run", "check", "report", "bench", "ssp", "crosscheck", "campaign", "design", "map")


def test_the_command_list_is_in_the_top_level_help_only(capsys):
    """python -m harness --help lists every command; a command's own --help gives its options,
    not the whole list again."""
    rc, top, _ = run(capsys, "--help")
    assert rc == 0
    listed = [ln.split()[0] for ln in top.split("commands (")[1].split("\n\n")[0].splitlines()[1:]
              if ln.startswith("  ") and not ln.startswith("   ")]
    assert sorted(listed) == sorted(COMMANDS)
    for cmd in COMMANDS:
        rc, out, _ = run(capsys, cmd, "--help")
        assert rc == 0 and f"usage: python -m harness {cmd}" in out, cmd
        others = [c for c in COMMANDS if c != cmd and any(ln.startswith(f"  {c} ") for ln in out.splitlines())]
        assert not others, f"{cmd} --help lists the commands {others}"
        assert "commands (" not in out, cmd


def test_a_bad_option_of_a_command_points_to_that_commands_help(capsys):
    rc, _, err = run(capsys, "check", "--checks-workers", "zero", "x")
    assert rc == 2 and "(see python -m harness check --help)" in one_line(err)
    rc, _, err = run(capsys, "bench", "--no-such-option")   # bench parses its own options
    assert rc == 2 and "--no-such-option (see python -m harness bench --help)" in one_line(err)


def test_bad_option_is_one_line_exit_2(capsys):
    rc, _, err = run(capsys, "paper", "--betas", "two")
    assert rc == 2 and "--betas" in one_line(err)
    rc, _, err = run(capsys, "frobnicate")
    assert rc == 2
    one_line(err)


# ------------------------------------------------------------------------------------- check cmd

def test_check_passes_with_exit_0(results_dir, capsys, monkeypatch):
    fake_checks(monkeypatch, True)
    rc, out, err = run(capsys, "check", str(results_dir))
    assert rc == 0, err
    assert "PASS  bound (40)" in out and "2 of 2 checks pass" in out
    assert not (results_dir / "report.md").exists()  # check writes nothing


def test_check_fails_with_exit_1(results_dir, capsys, monkeypatch):
    fake_checks(monkeypatch, False)
    rc, out, err = run(capsys, "check", str(results_dir))
    assert rc == 1
    assert re.search(r"^  FAIL +bound \(40\)  ", out, re.M) and "bound (40)" in one_line(err)


def test_checks_unavailable_exit_1(results_dir, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "harness.paper.checks", None)  # import fails
    rc, _, err = run(capsys, "check", str(results_dir))
    assert rc == 1 and "checks unavailable" in one_line(err)


def test_crashing_checks_exit_1(results_dir, capsys, monkeypatch):
    mod = fake_checks(monkeypatch, True)
    mod.run_checks = lambda results: 1 / 0  # noqa: ARG005
    rc, _, err = run(capsys, "check", str(results_dir))
    assert rc == 1 and "ZeroDivisionError" in one_line(err)


def test_check_on_a_folder_that_is_not_a_result(tmp_path, capsys):
    rc, _, err = run(capsys, "check", str(tmp_path))
    assert rc == 2 and "summary.json" in one_line(err)


def test_report_renders_the_checks_and_plots(results_dir, tmp_path, capsys, monkeypatch):
    out = tmp_path / "copy"
    shutil.copytree(results_dir, out)
    fake_checks(monkeypatch, False, with_bound=True)
    from harness.output.svg import GENERATOR
    (out / "q_tilde_caption.png").write_bytes(b"an older version's figure of this case")
    (out / "q_tilde_gone.svg").write_text(f"<svg><metadata>{GENERATOR}</metadata></svg>")   # a case no longer there
    for f in ("photo.png", "inputs_sketch.png", "bound_derivation.svg"):   # the user's
        (out / f).write_bytes(b"the user's")
    rc, _, _ = run(capsys, "report", str(out))
    assert rc == 1
    assert not (out / "q_tilde_caption.png").exists() and not (out / "q_tilde_gone.svg").exists()
    assert all((out / f).read_bytes() == b"the user's" for f in ("photo.png", "inputs_sketch.png", "bound_derivation.svg"))
    rep = (out / "report.md").read_text()
    assert "**FAIL**: 1 of 2 checks pass" in rep
    assert "| bound (40) | **FAIL** |" in rep and "eps_q" in rep and "delta_beta" in rep
    assert "| caption_beta2 | 2 |" in rep and "h_lim [us]" in rep and "Wall time" in rep
    tabs = markdown.assert_tables_well_formed(rep, at_least=4)   # a pipe in a cell is escaped
    assert any("max \\|x\\| [V]" in head for head, _ in tabs)
    for f in ("fig3_trajectory.svg", "q_tilde_caption.svg", "bound_caption.svg", "inputs_caption.svg"):
        assert (out / f).is_file() and f"]({f})" in rep
        ET.fromstring((out / f).read_bytes())   # well-formed XML
        assert (out / f).read_bytes().startswith(b'<svg xmlns="http://www.w3.org/2000/svg"')


def test_paper_run_end_to_end_exit_0(tmp_path, capsys, monkeypatch):
    fake_checks(monkeypatch, True)
    out = tmp_path / "p"
    rc, stdout, err = run(capsys, "paper", *SHORT, "-o", str(out))
    assert rc == 0, err
    assert "co-simulation wall time" in stdout and (out / "report.md").is_file()
    assert read_results(out).cases[0].name == "caption_beta2"
    doc = json.loads((out / "checks.json").read_text())
    assert doc["all_pass"] is True and [c["name"] for c in doc["checks"]]


def test_the_console_gives_the_steps_taken_not_the_newton_step_cap(tmp_path, capsys):
    """A variable-step run's header cannot know its steps: it prints h as a cap, and each case's
    line at the end gives the steps it took (summary.json's); a fixed-step run's header gives
    its steps, which are the ones taken."""
    out = tmp_path / "n"
    rc, stdout, err = run(capsys, "paper", "--T", "0.05", "--betas", "2,4", "--cases", "caption", "--progress",
                          "--coupling", "newton", "--no-check", "-o", str(out))
    assert rc == 0, err
    assert "finished caption_beta2" in err and "steps/s" not in err   # no rate of steps it cannot count
    cases = json.loads((out / "summary.json").read_text())["cases"]
    head = stdout.split("\n  caption_beta2")[0]
    assert "steps = " not in stdout and "variable steps" in head
    for c in cases:
        plan_line, end_line = [ln for ln in stdout.splitlines() if ln.startswith(f"  {c['name']} ")]
        assert plan_line.endswith(f"h <= {c['h_max'] * 1e6:g} us (cap)")
        assert f", {c['n_steps']:,} macro steps" in end_line and c["n_steps"] > 10 and "us/macro step)" in end_line
    assert f"{sum(c['n_steps'] for c in cases):,} steps taken" in stdout
    from harness.output.report import cases_rows   # the report's cases table says the same
    rows = cases_rows(read_results(out))
    assert [r["macro steps"] for r in rows] == [c["n_steps"] for c in cases]
    assert all("longest h [us]" in r and r["Newton iterations"] > 0 for r in rows)
    from harness.output.report import render   # and "how the numbers were made" describes this master
    how = render(read_results(out), None, "not run", []).split("## How the numbers were made")[1]
    assert "harness/coupling/newton.py" in how and "h_fraction" not in how and "error control" in how
    out = tmp_path / "e"
    rc, stdout, err = run(capsys, "paper", *SHORT[:-1], "--progress", "--no-check", "-o", str(out))
    assert rc == 0, err
    assert "Msteps/s" in err
    (c,) = json.loads((out / "summary.json").read_text())["cases"]
    assert f"1 case(s), T = 0.003 s, {c['n_steps']:,} steps," in stdout and f"steps = {c['n_steps']:,}" in stdout
    assert f", {c['n_steps']:,} steps, " in stdout.splitlines()[-2]
    (row,) = cases_rows(read_results(out))
    assert row["steps"] == c["n_steps"] and "h [us]" in row
    assert not {"Newton iterations", "rollbacks", "halvings", "macro steps"} & set(row)   # not the explicit's zeros
    how = render(read_results(out), None, "not run", []).split("## How the numbers were made")[1]
    assert "Gauss-Seidel coupling" in how and "h_fraction x h_lim" in how and "newton.py" not in how


# ----------------------------------------------------------------------------------- bad inputs

def test_step_above_the_limit_refused_with_both_numbers(tmp_path, capsys):
    rc, _, err = run(capsys, "paper", *SHORT, "--h", "2e-5", "-o", str(tmp_path / "o"))
    line = one_line(err)
    assert rc == 2
    assert "h = 2e-05 s" in line and "h_lim = 9.80499e-06 s" in line
    assert not (tmp_path / "o" / "summary.json").exists()
    rc, _, err = run(capsys, "paper", *SHORT, "--h-fraction", "1.5", "-o", str(tmp_path / "o"))
    assert rc == 2 and "h_lim" in one_line(err)


def _scenario(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.json"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,expect", [
    ('{"T": 0.01, "betaz": [2]}', "betaz: unknown key"),
    ('{"T": "five"}', "T: expected a number"),
    ('{"T": NaN}', "NaN is not a number"),
    ('{"T": -1}', "T: must be > 0"),
    ('{"betas": [2, Infinity]}', "Infinity is not a number"),
    ('{"betas": []}', "betas"),
    ('{"cases": [{"name": "a", "q_tilde0_deg": [1]}]}', "cases[0].q_tilde0_deg"),
    ('{"cases": [{"name": "a", "q_tilde0_deg": [1, 2], "q0_deg": [1, 2]}]}', "exactly one"),
    ('{"step": {"h": true}}', "step.h: expected a number"),
    ('{"plant": {"q0[1]": 1.0}}', "plant.q0[1]: cannot be set here"),
    ('{"controller": {"beta": 3}}', "controller.beta: cannot be set here"),
    ('{"trajectory": {"type": "spline"}}', "trajectory.type"),
    ('{"trajectory": {"a": 2, "q_f": [1, 2]}}', "trajectory.q_f: unknown key"),
    ('{"T": 0.01', "not valid JSON"),
    ('[1, 2]', "expected a mapping"),
])
def test_scenario_errors_exit_2_one_line(tmp_path, capsys, text, expect):
    rc, _, err = run(capsys, "run", str(_scenario(tmp_path, text)), "--no-check", "-o", str(tmp_path / "o"))
    line = one_line(err)
    assert rc == 2 and expect in line and "s.json" in line


@pytest.mark.parametrize("text,expect", [
    ('{"T": 0.002, "betas": [2], "plant": {"mass1": 1.0}}', "plant parameter 'mass1'"),
    ('{"T": 0.002, "betas": [2], "plant": {"m1": -1.0}}', "m1"),
    ('{"T": 0.002, "betas": [2], "controller": {"gamma_0": 0}}', "gamma_0"),
])
def test_parameter_errors_exit_2_one_line(tmp_path, capsys, text, expect):
    rc, _, err = run(capsys, "run", str(_scenario(tmp_path, text)), "--no-check", "-o", str(tmp_path / "o"))
    assert rc == 2 and expect in one_line(err)


def test_missing_scenario_file(tmp_path, capsys):
    rc, _, err = run(capsys, "run", str(tmp_path / "nope.json"))
    assert rc == 2 and "no such scenario file" in one_line(err)


def test_toml_scenario(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('name = "t"\nT = 0.002\nbetas = [2]\n[[cases]]\nname = "z"\nq_tilde0_deg = [0, 0]\n')
    rc, _, err = run(capsys, "run", str(p), "--no-check", "--no-progress", "-o", str(tmp_path / "o"))
    assert rc == 0, err
    assert read_results(tmp_path / "o").cases[0].name == "z_beta2"
    p.write_text("T = nan\n")
    rc, _, err = run(capsys, "run", str(p), "--no-check", "-o", str(tmp_path / "o"))
    assert rc == 2 and "T: must be finite" in one_line(err)


def test_swapped_fmus_exit_2(tmp_path, capsys):
    rc, _, err = run(capsys, "paper", *SHORT, "--plant", str(paths.DEFAULT_CONTROLLER),
                     "--controller", str(paths.DEFAULT_PLANT), "-o", str(tmp_path / "o"))
    line = one_line(err)
    assert rc == 2 and "swapped" in line and "oya_controller" in line


def test_missing_fmu_exit_2(tmp_path, capsys):
    rc, _, err = run(capsys, "paper", *SHORT, "--plant", str(tmp_path / "none.fmu"), "-o", str(tmp_path / "o"))
    assert rc == 2 and "no such FMU file" in one_line(err)


def test_not_a_zip_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"this is not an FMU\n" * 10)
    rc, _, err = run(capsys, "paper", *SHORT, "--controller", str(bad), "-o", str(tmp_path / "o"))
    assert rc == 2 and "not a zip" in one_line(err)


def test_truncated_fmu_exit_2(tmp_path, capsys):
    data = paths.DEFAULT_PLANT.read_bytes()
    bad = tmp_path / "trunc.fmu"
    bad.write_bytes(data[: len(data) // 2])
    rc, _, err = run(capsys, "paper", *SHORT, "--plant", str(bad), "-o", str(tmp_path / "o"))
    line = one_line(err)
    assert rc == 2 and "trunc.fmu" in line


def test_fmu_lacking_a_connected_variable_exit_2(tmp_path, capsys):
    src = paths.DEFAULT_PLANT
    bad = tmp_path / "renamed.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'name="I_P[2]"', b'name="I_P_2"')
            zout.writestr(item, data)
    rc, _, err = run(capsys, "paper", *SHORT, "--plant", str(bad), "-o", str(tmp_path / "o"))
    assert rc == 2 and "I_P[2]" in one_line(err)


def test_unwritable_output_folder_exit_2(tmp_path, capsys):
    f = tmp_path / "a_file"
    f.write_text("x")
    rc, _, err = run(capsys, "paper", *SHORT, "--no-check", "-o", str(f / "sub"))
    assert rc == 2 and "cannot write the output folder" in one_line(err)
    rc, _, err = run(capsys, "paper", *SHORT, "--no-check", "-o", str(f))
    assert rc == 2 and "is a file" in one_line(err)


def test_unknown_case_and_bad_override(tmp_path, capsys):
    rc, _, err = run(capsys, "paper", "--cases", "nope", "--no-check", "-o", str(tmp_path / "o"))
    assert rc == 2 and "no case 'nope'" in one_line(err)


def test_the_results_reach_the_disk_before_their_rename_and_the_figures_and_report_need_not(
        tmp_path, capsys, monkeypatch):
    """The CSVs and summary.json are fsynced before they replace anything (a crash of the
    machine leaves them whole or absent); the figures and report.md, drawn from them again by
    `harness report`, are written atomically without the fsync (a few ms each)."""
    fake_checks(monkeypatch, True, with_bound=True)
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "res"
    rc, _, _ = run(capsys, "paper", *SHORT, "-j", "1", "-o", str(out))
    assert rc == 0
    names = {Path(f).name.split(".")[1] + "." + Path(f).name.split(".")[2] for f in synced}  # .<name>.<x>.tmp
    assert {"caption_beta2.csv", "summary.json"} <= names
    figures = {f.name for f in out.glob("*.svg")}
    assert figures and (out / "report.md").is_file()
    assert not names & (figures | {"report.md"})


def test_summary_is_strict_json(results_dir):
    doc = json.loads((results_dir / "summary.json").read_text(), parse_constant=lambda c: 1 / 0)
    assert doc["complete"] is True and len(doc["cases"]) == 2


def test_a_worker_dying_in_the_checks_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    """The figures and monolithic solves run in forked workers: one killed mid-task (here the
    one drawing the u_P/I_P figures) must not hang the run or hide the verdict."""
    import os

    from harness.output import plots
    orig = plots.make_plots

    def dying(results, out, checks=None, parts=plots.PARTS):  # noqa: ANN001, ANN202
        if "inputs" in parts:
            os._exit(3)
        return orig(results, out, checks, parts)

    monkeypatch.setattr(plots, "make_plots", dying)
    out = tmp_path / "k"
    rc, _, err = run(capsys, "paper", *SHORT, "--checks-workers", "2", "-o", str(out))
    assert rc == 1
    assert "plots failed: BrokenProcessPool" in err and (out / "report.md").is_file()


def test_the_parallel_finish_checks_what_the_serial_one_does(tmp_path, capsys, monkeypatch):
    """With check workers the run hands its rows over (no CSV read back), draws the figures in
    the workers and the bound figures here, as soon as the bound check is computed (before the
    hypotheses): the same checks.json and the same figure files as `report` with one process,
    which reads everything from the folder."""
    from harness.output import plots
    from harness.paper import checks as real_checks
    events: list[str] = []
    real_plots, real_hyp = plots.make_plots, real_checks.check_hypotheses

    def plots_spy(results, out, checks=None, parts=plots.PARTS):  # noqa: ANN001, ANN202 (records here only)
        events.append("plots " + ",".join(parts))
        return real_plots(results, out, checks, parts)

    def hyp_spy(results):  # noqa: ANN001, ANN202
        events.append("hypotheses")
        return real_hyp(results)

    monkeypatch.setattr(plots, "make_plots", plots_spy)
    monkeypatch.setattr(real_checks, "check_hypotheses", hyp_spy)
    out = tmp_path / "par"
    # T = 3 ms: Corollary 1 fails (exit 1) on both paths alike
    rc, _, err = run(capsys, "paper", *SHORT, "--betas", "2,4", "--checks-workers", "2", "-o", str(out))
    assert "plots failed" not in err and "checks crashed" not in err, err
    assert events == ["plots bound", "hypotheses"]   # the early figures: in the workers
    serial = tmp_path / "ser"
    shutil.copytree(out, serial)
    for f in serial.glob("*.svg"):
        f.unlink()
    (serial / "checks.json").unlink()
    rc_serial, _, err = run(capsys, "report", str(serial), "--checks-workers", "1")
    assert rc_serial == rc and "plots failed" not in err, err
    assert (out / "checks.json").read_bytes() == (serial / "checks.json").read_bytes()
    figs = sorted(f.name for f in out.glob("*.svg"))
    assert figs == sorted(f.name for f in serial.glob("*.svg"))
    assert {"fig3_trajectory.svg", "q_tilde_caption.svg", "bound_caption.svg", "inputs_caption.svg"} <= set(figs)
    assert all((out / f).read_bytes() == (serial / f).read_bytes() for f in figs)   # the same drawing
    rep = (out / "report.md").read_text()
    assert all(f"]({f})" in rep for f in figs)


def test_a_checks_module_without_the_ready_hook_still_gets_its_bound_figures(tmp_path, capsys, monkeypatch):
    fake_checks(monkeypatch, True, with_bound=True)   # run_checks(results, workers): no ready
    out = tmp_path / "p"
    rc, _, err = run(capsys, "paper", *SHORT, "--checks-workers", "2", "-o", str(out))
    assert rc == 0, err
    assert (out / "bound_caption.svg").is_file() and "](bound_caption.svg)" in (out / "report.md").read_text()
