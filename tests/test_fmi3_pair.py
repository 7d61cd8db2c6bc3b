"""The harness runs an FMI 3.0 pair like an FMI 2.0 pair, bitwise.

The FMI 3.0 FMUs (dist/*_fmi3.fmu) have the FMI 2.0 FMUs' variables, value references and units,
and the same model code: every coupling scheme, with the C kernel and the Python loop, must give
bitwise the same CSV files (and case summaries) on the paper's scenario, a short horizon here
(the full paper is compared by hand: docs/harness.md). A mixed pair (one FMU of each version)
too; an FMU of the other version where one was expected, or an FMU that is not what it says,
is an error of one line (exit 2), never a crash."""
from __future__ import annotations

import ctypes
import json
import zipfile
from pathlib import Path

import pytest

from harness.cli import main as cli_main
from harness.coupling.kernels import fastloop, newton as newton_kernel
from harness.execution import case as case_run
from harness.execution import planning
from harness.execution.scenario import PAPER_SCENARIO, from_dict, load_scenario
from harness.output.report import write_report
from harness.output.results import read_results
from harness.system import errors, paths
from harness.system.fmu import DISCARD, FMICallException, Fmu, load

P2, C2, P3, C3 = paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER, paths.DEFAULT_PLANT3, paths.DEFAULT_CONTROLLER3
WALL = ("wall_s", "us_per_step")   # the only case-summary entries that may differ between two runs


def paper(tmp_path: Path, fmi: int, *options: str) -> Path:
    """`python -m harness paper --fmi <fmi> --no-check ...` into its own folder, in this process."""
    out = tmp_path / f"fmi{fmi}"
    rc = cli_main(["paper", "--fmi", str(fmi), "--no-check", "--no-progress", "-j", "1", "-o", str(out), *options])
    assert rc == 0
    return out


def assert_same_results(a: Path, b: Path) -> int:
    """Every CSV byte for byte, and the case summaries equal (extrema, counts, parameters, steps)
    but for the wall times; the number of CSV files compared."""
    csvs = sorted(p.name for p in a.glob("*.csv"))
    assert csvs and csvs == sorted(p.name for p in b.glob("*.csv"))
    for name in csvs:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    strip = [[{k: v for k, v in c.items() if k not in WALL} for c in s["cases"]] for s in (sa, sb)]
    assert strip[0] == strip[1]
    return len(csvs)


def versions(out: Path) -> dict[str, str]:
    fmus = json.loads((out / "summary.json").read_text())["fmus"]
    return {k: fmus[k]["fmiVersion"] for k in ("plant", "controller")}


# ------------------------------------------------------------------ the paper, FMI 3.0 against 2.0

# the paper's scenario on a short horizon: the first 2 ms are the electrical transient, 408 to 5160
# steps a case (every step is a row of the CSV then)
SHORT = ("--T", "0.002")                                                   # all 9 cases
FEW = ("--T", "0.002", "--cases", "caption,zero", "--betas", "2,10")      # 4 cases


@pytest.mark.parametrize("coupling,loop,options", [
    ("gauss-seidel", "c", SHORT), ("jacobi", "c", FEW), ("newton", "c", FEW),
    ("gauss-seidel", "python", FEW), ("jacobi", "python", FEW),
    ("newton", "python", ("--T", "0.003", "--cases", "caption", "--betas", "2")),
])
def test_the_fmi3_pair_gives_the_fmi2_pairs_csvs_bitwise(tmp_path: Path, coupling: str, loop: str,
                                                         options: tuple[str, ...]) -> None:
    """The Newton master too: its CSVs are bitwise equal (not only within its tolerance), since
    setting the derivative inputs before a step is bitwise fmi2SetRealInputDerivatives."""
    opts = ("--coupling", coupling, "--loop", loop, *options)
    a, b = paper(tmp_path, 2, *opts), paper(tmp_path, 3, *opts)
    assert versions(a) == {"plant": "2.0", "controller": "2.0"}
    assert versions(b) == {"plant": "3.0", "controller": "3.0"}
    n = assert_same_results(a, b)
    assert n == (9 if "--cases" not in options else len(options[3].split(",")) * len(options[5].split(",")))


def test_the_run_and_its_report_name_each_fmus_version(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "r"
    rc = cli_main(["paper", "--fmi", "3", "--controller", str(C2), "--T", "0.002", "--cases", "caption",
                   "--betas", "2", "--no-check", "--no-progress", "-o", str(out)])
    assert rc == 0
    assert f"FMUs: plant FMI 3.0 ({P3}), controller FMI 2.0 ({C2})" in capsys.readouterr().out
    assert versions(out) == {"plant": "3.0", "controller": "2.0"}
    text = write_report(read_results(out), None, "not run here", []).read_text()
    assert "- plant FMU: `" + str(P3) + "` (FMI 3.0, rled_plant," in text
    assert "- controller FMU: `" + str(C2) + "` (FMI 2.0, oya_controller," in text


# ---------------------------------------------------------------------------------- mixed pairs

def simulate(tmp_path: Path, plant: Path, controller: Path, coupling: str, loop: str = "c",
             T: float = 0.01) -> case_run.Simulated:
    scen = load_scenario(PAPER_SCENARIO).with_overrides(T=T, betas=[4.0], cases=["caption"])
    (plan,) = planning.make_plans(scen, tmp_path, plant, controller, coupling=coupling, loop=loop)
    return case_run.simulate(plan)


@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi", "newton"])
def test_a_mixed_pair_runs_bitwise_as_the_fmi2_pair(tmp_path: Path, coupling: str) -> None:
    ref = simulate(tmp_path, P2, C2, coupling)
    for plant, controller in ((P2, C3), (P3, C2)):
        sim = simulate(tmp_path, plant, controller, coupling)
        assert sim.rows.tobytes() == ref.rows.tobytes(), (plant.name, controller.name)
        assert sim.summary["extrema"] == ref.summary["extrema"]
        assert sim.summary["counts"] == ref.summary["counts"]


# --------------------------------------------------------------- the wrapper and its FMI 3.0 path

def test_the_wrapper_loads_both_versions_and_names_their_functions(tmp_path: Path) -> None:
    f2, f3 = load(C2, "c2"), load(C3, "c3")
    try:
        assert (f2.fmi, f3.fmi, f2.fmi_version, f3.fmi_version) == (2, 3, "2.0", "3.0")
        assert [f.function_name("step") for f in (f2, f3)] == ["fmi2DoStep", "fmi3DoStep"]
        assert [f.function_name("get_state") for f in (f2, f3)] == ["fmi2GetFMUstate", "fmi3GetFMUState"]
        with pytest.raises(KeyError, match="FMI 3.0 has no function"):
            f3.function_name("set_input_derivatives")
        assert f2.derivative_inputs() == {}
        ders = f3.derivative_inputs()
        assert len(ders) == 12 and ders[("q_d[2]", 3)] == "der_3_q_d[2]" and ders[("q[1]", 1)] == "der_1_q[1]"
        names, orders = ["q[1]", "q_d[1]"], [2, 1]
        assert f2.input_derivative_vrs(names, orders) == [f2.vr["q[1]"], f2.vr["q_d[1]"]]
        assert f3.input_derivative_vrs(names, orders) == [f3.vr["der_2_q[1]"], f3.vr["der_1_q_d[1]"]]
        assert {n: f2.vr[n] for n in f2.vr} == {n: f3.vr[n] for n in f2.vr}   # the same value references
    finally:
        f2.free()
        f3.free()
    p3 = load(P3, "p3")
    try:
        assert p3.derivative_inputs() == {(f"u_P[{i}]", k): f"der_{k}_u_P[{i}]" for i in (1, 2) for k in (1, 2)}
        assert p3.input_derivative_vrs(["u_P[2]"], [1]) == [p3.vr["der_1_u_P[2]"]]
        with pytest.raises(KeyError, match=r"has no input der_3_u_P\[1\]"):
            p3.input_derivative_vrs(["u_P[1]"], [3])
    finally:
        p3.free()


def _initialised(path: Path, name: str) -> Fmu:
    f = load(path, name)
    f.set({"beta": 4.0})
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    f.set({"q[1]": 1.0, "q[2]": -0.8, "q_d[1]": 1.05, "q_d[2]": -0.78})
    f.exit_initialization_mode()
    return f


def test_input_derivatives_through_the_wrapper_are_the_same_step_in_both_versions() -> None:
    """set_input_derivatives then do_step: the same outputs, bitwise, whether it is
    fmi2SetRealInputDerivatives or fmi3SetFloat64 on the derivative inputs; and the FMU states
    (get, set, free) through the same calls."""
    out = {}
    for path in (C2, C3):
        f = _initialised(path, path.stem)
        try:
            state = ctypes.c_void_p()
            assert f.save_state(state)
            f.set_input_derivatives(["q[1]", "q[2]", "q_d[1]", "q[1]"], [1, 1, 2, 3], [0.3, -0.2, 5.0, 40.0])
            f.do_step(0.0, 1e-4, False)
            first = f.get(["u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]"])
            assert f.restore_state(state)
            f.set_input_derivatives(["q[1]", "q[2]", "q_d[1]", "q[1]"], [1, 1, 2, 3], [0.3, -0.2, 5.0, 40.0])
            f.do_step(0.0, 1e-4, False)
            assert f.get(["u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]"]) == first
            f.free_state(state)
            out[f.fmi] = first
        finally:
            f.free()
    assert out[2] == out[3]


class _Slave:
    """Stands in for fmpy's FMU3Slave: a DoStep that reports an early return or asks to terminate
    (doStep, as fmpy's; and the binary's function table, every entry that DoStep)."""

    def __init__(self, step, step_flags: tuple[bool, bool]) -> None:  # noqa: ANN001
        self._functions = {n: step for n in ("fmi3GetFloat64", "fmi3SetFloat64", "fmi3DoStep")}
        self.component = 1
        self.flags = step_flags

    def doStep(self, t: float, h: float, no_set_prior: bool) -> tuple[bool, bool, bool, float]:  # noqa: N802
        return False, self.flags[0], self.flags[1], t


DOSTEP3 = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool,
                           ctypes.POINTER(ctypes.c_bool), ctypes.POINTER(ctypes.c_bool),
                           ctypes.POINTER(ctypes.c_bool), ctypes.POINTER(ctypes.c_double))


def _step3(calls: list[float], early_from: int, flag: int = 2):  # noqa: ANN202
    """An fmi3DoStep returning OK that, from call early_from + 1 on, sets terminateSimulation
    (flag 1) or earlyReturn (flag 2)."""
    def step(c, t, h, no_prior, event, terminate, early, last):  # noqa: ANN001, ANN202
        calls.append(t)
        late = len(calls) > early_from
        event[0], terminate[0], early[0] = False, late and flag == 1, late and flag == 2
        last[0] = t if late else t + h
        return 0
    return DOSTEP3(step)


@pytest.mark.parametrize("flag", [1, 2])
def test_an_fmi3_step_that_does_not_reach_t_plus_h_is_a_discard(flag: int) -> None:
    """fmi3DoStep with status OK but terminateSimulation or earlyReturn: not at t + h, so a
    failed step (status Discard) through Fmu.do_step and the Python loop's raw call."""
    calls: list[float] = []
    step = _step3(calls, 0, flag)
    f = Fmu(path=Path("fake_fmi3.fmu"), instance_name="fake", model_description=None,
            slave=_Slave(step, (flag == 1, flag == 2)), vr={}, unzip_dir=Path("."), fmi=3)
    with pytest.raises(FMICallException) as exc:
        f.do_step(0.0, 1e-3)
    assert exc.value.status == DISCARD
    _, _, raw_step = f.raw_calls()
    assert raw_step(1, 0.0, 1e-3, 1) == DISCARD and len(calls) == 1


def test_the_c_kernels_treat_an_early_fmi3_return_as_a_failed_step() -> None:
    """fastloop's and the Newton kernel's fmi3DoStep adapters: steps 1-3 reach t + h, the 4th
    returns early (status OK): the kernels see status 2 there."""
    calls: list[float] = []
    step = _step3(calls, 3)
    addr = ctypes.cast(step, ctypes.c_void_p).value
    fm = fastloop.fl_fmu(1, 0, 0, addr, 3)
    assert fastloop.library().fl_time_dostep(ctypes.byref(fm), 0.0, 1e-3, 10) == DISCARD
    assert len(calls) == 4
    GETSTATE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p))
    SETSTATE = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)
    keep = [GETSTATE(lambda c, p: 0), SETSTATE(lambda c, p: 0)]
    g, s = (ctypes.cast(k, ctypes.c_void_p).value for k in keep)
    cfg = newton_kernel.nw_config()
    cfg.plant = newton_kernel.nw_fmu(1, 0, 0, addr, g, s, g, None, 3)
    cfg.ctrl = newton_kernel.nw_fmu(2, 0, 0, addr, g, s, g, None, 3)
    st = newton_kernel.nw_state()
    calls.clear()
    # 3 macro steps of 2 evaluations (plant, controller each): the 4th doStep, the controller's of
    # the 2nd evaluation, returns early
    assert newton_kernel.library().nw_floor(ctypes.byref(cfg), ctypes.byref(st), 0.0, 1e-3, 3, 6) == DISCARD
    assert len(calls) == 4


# ------------------------------------------------------- FMUs of the other version, or not what they say

def test_explicit_paths_of_the_other_version_run(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--fmi only picks the defaults: a 2.0 FMU with --fmi 3 (and a 3.0 one with --fmi 2) is coupled."""
    for fmi, opt, path in ((3, "--plant", P2), (2, "--controller", C3)):
        out = tmp_path / f"o{fmi}"
        rc = cli_main(["paper", "--fmi", str(fmi), opt, str(path), "--T", "0.002", "--cases", "caption",
                       "--betas", "2", "--no-check", "--no-progress", "-o", str(out)])
        assert rc == 0, capsys.readouterr().err
        assert versions(out) == {"plant": "2.0", "controller": "3.0"}   # --fmi 3's controller, --fmi 2's plant


def _rewrite(src: Path, dst: Path, edit) -> Path:  # noqa: ANN001
    """A copy of an FMU with its modelDescription.xml edited."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


def _bad_input(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    rc = cli_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("harness: error: "), err
    return err[0]


@pytest.mark.parametrize("which", ["3.0 binary, 2.0 description", "2.0 binary, 3.0 description"])
def test_an_fmu_that_is_not_the_version_it_says_is_one_line_of_error(tmp_path: Path, which: str,
                                                                      capsys: pytest.CaptureFixture) -> None:
    if which.startswith("3.0"):
        fmu = _rewrite(P3, tmp_path / "p.fmu", lambda x: x.replace('fmiVersion="3.0"', 'fmiVersion="2.0"', 1))
    else:
        fmu = _rewrite(P2, tmp_path / "p.fmu", lambda x: x.replace('fmiVersion="2.0"', 'fmiVersion="3.0"', 1))
    msg = _bad_input(["paper", "--plant", str(fmu), "--T", "0.002", "--no-check", "--no-progress",
                      "-o", str(tmp_path / "o")], capsys)
    assert str(fmu) in msg


def test_swapped_fmi3_fmus_and_a_missing_one_are_one_line_of_error(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture) -> None:
    msg = _bad_input(["paper", "--fmi", "3", "--plant", str(C3), "--controller", str(P3), "--T", "0.002",
                      "--no-check", "--no-progress", "-o", str(tmp_path / "o")], capsys)
    assert "are --plant and --controller swapped?" in msg
    moved = tmp_path / "dist"
    msg = _bad_input(["paper", "--fmi", "3", "--controller", str(moved / C3.name), "--T", "0.002", "--no-check",
                      "--no-progress", "-o", str(tmp_path / "o")], capsys)
    assert "no such FMU file" in msg


def test_an_fmi3_controller_without_derivative_inputs_is_refused_by_newton_only(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Without the der_k inputs the Newton master cannot feed the controller q(t) as a curve: a
    clear error before any run; the explicit schemes need none."""
    fmu = _rewrite(C3, tmp_path / "c.fmu",
                   lambda x: "\n".join(line for line in x.splitlines() if 'name="der_' not in line))
    base = ["paper", "--fmi", "3", "--controller", str(fmu), "--T", "0.002", "--cases", "caption", "--betas", "2",
            "--no-check", "--no-progress"]
    msg = _bad_input([*base, "--coupling", "newton", "-o", str(tmp_path / "n")], capsys)
    assert "the Newton master needs the controller's input derivatives" in msg and "der_1_q[1]" in msg
    assert cli_main([*base, "-o", str(tmp_path / "gs")]) == 0
    with pytest.raises(errors.InputError, match="input derivatives"):
        simulate(tmp_path, P3, fmu, "newton")


@pytest.mark.parametrize("loop", ["c", "python"])
def test_an_fmi3_fmu_error_is_reported_with_its_fmi3_function(tmp_path: Path, loop: str) -> None:
    """An unstable step: the FMI 3.0 plant refuses a runaway step; the message names fmi3DoStep,
    at the time and step the FMI 2.0 pair fails."""
    d = {"T": 0.004, "betas": [2.0], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}],
         "step": {"h_fraction": 1.2, "allow_unstable": True},
         "divergence": {"max_abs_I_P": 1e300, "max_abs_u_P": 1e300, "max_abs_q": 1e300, "scale_factor": 1}}
    msgs = {}
    for fmi, (plant, controller) in paths.DEFAULT_FMUS.items():
        (plan,) = planning.make_plans(from_dict(d), tmp_path, plant, controller, loop=loop)
        with pytest.raises(errors.RunError) as exc:
            case_run.simulate(plan)
        msgs[fmi] = str(exc.value)
    assert "the plant FMU's fmi3DoStep returned Error at t = " in msgs[3], msgs[3]
    assert msgs[3] == msgs[2].replace("fmi2DoStep", "fmi3DoStep"), msgs


def test_the_fmi_option_is_documented_and_checked(capsys: pytest.CaptureFixture) -> None:
    for cmd in ("run", "paper", "main", "campaign", "design", "ssp"):
        assert cli_main([cmd, "--help"]) == 0
        text = capsys.readouterr().out
        assert "--fmi {2,3}" in text and "dist/rled_plant_fmi3.fmu" in text, cmd
    assert cli_main(["paper", "--fmi", "4"]) == 2
    assert "invalid choice: 4" in capsys.readouterr().err
