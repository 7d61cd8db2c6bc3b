"""FMI behaviour every FMU of the project must show, checked for each of them, FMI 2.0 and 3.0.

One suite over both FMUs (like the Reference FMUs' tests/test_targets.py loops over every model):
validation by two independent tools, the shared library's exports and dependencies, instantiation
(wrong GUID, model exchange), the call sequence, null instance, bad step sizes and communication
points, refused values (non-finite, all or nothing), reset, log categories, FMU state get/set and
(de)serialisation (in this process and in a fresh one, corrupted or foreign states refused), two
interleaved instances of one loaded library. A small per-model table (MODELS) supplies what
differs: the inputs that initialise it, random inputs and step sizes, another legal parameter set,
names of outputs and fixed parameters. The equations and physics of each model are tested in
test_plant_fmu.py and test_controller_fmu.py.

Every model runs twice: as the FMI 2.0 FMU and as the FMI 3.0 FMU (keys plant_fmi3,
controller_fmi3), both through harness.system.fmu.Fmu, the harness's own wrapper, with its
version-neutral calls (log lines are looked for under the FMI 3.0 function names:
fmi3_adapter.rename). Where the two versions differ (instantiation arguments, configuration mode,
null instances, the exported function set), a test of each version's own, on fmpy's FMU2Slave or
FMU3Slave (Fmu.slave).
"""
from __future__ import annotations

import ctypes
import json
import math
import re
import struct
import subprocess
import sys
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi2 import fmi2CoSimulation, fmi2ModelExchange
from fmpy.validation import validate_fmu

from fmi_exports import required_functions
from fmi_raw import FmuLike, assert_logged, expect_error, fmi_word, mentions, raw_instances
from harness.system.fmu import Fmu, load

ROOT = Path(__file__).resolve().parents[1]
FMUTOOL = ROOT / ".venv" / "bin" / "fmutool"
MakeFmu = Callable[..., Fmu]
Inputs = dict[str, float]

DEG = math.pi / 180.0


# ================================================================ the per-model table


def plant_init_inputs(f: FmuLike) -> Inputs:
    """u_P = u_hold + [5, -3] V (read in initialisation mode): the arm moves."""
    u_hold = f.get(["u_hold[1]", "u_hold[2]"])
    return {"u_P[1]": u_hold[0] + 5.0, "u_P[2]": u_hold[1] - 3.0}


def plant_random_inputs(rng: np.random.Generator) -> Inputs:
    return {"u_P[1]": float(rng.uniform(0.0, 20.0)), "u_P[2]": float(rng.uniform(-8.0, 12.0)),
            "tau_dist[1]": float(rng.uniform(-1.0, 1.0)), "tau_dist[2]": float(rng.uniform(-1.0, 1.0))}


def plant_random_step(rng: np.random.Generator) -> float:
    return float(rng.choice([1e-4, 3e-5, 2e-3, 1e-6, 5e-4]))


def controller_inputs(q: Sequence[float], I_P: Sequence[float], q_d: Sequence[float],
                      q_d_dot: Sequence[float]) -> Inputs:
    out: Inputs = {}
    for name, v in (("q", q), ("I_P", I_P), ("q_d", q_d), ("q_d_dot", q_d_dot)):
        out[f"{name}[1]"], out[f"{name}[2]"] = float(v[0]), float(v[1])
    return out


Q0 = np.array([65.0, -40.0]) * DEG  # Section IV
QD0 = np.array([60.0, -45.0]) * DEG


def controller_init_inputs(f: FmuLike) -> Inputs:
    return controller_inputs(Q0, [1.5, -0.5], QD0, [0.0, 0.0])


def controller_random_inputs(rng: np.random.Generator) -> Inputs:
    return controller_inputs(Q0 + rng.uniform(-0.4, 0.4, 2), rng.uniform(-30.0, 30.0, 2),
                             QD0 + rng.uniform(-0.4, 0.4, 2), rng.uniform(-2.0, 2.0, 2))


def controller_random_step(rng: np.random.Generator) -> float:
    return float(10.0 ** rng.uniform(-7.0, -3.0))


@dataclass(frozen=True)
class Model:
    kind: str                                   # make_fmu's name for it
    ident: str                                  # modelIdentifier
    outputs: tuple[str, ...]                    # read along trajectories
    calculated: tuple[str, ...]                 # calculated parameters
    init_inputs: Callable[[FmuLike], Inputs]    # inputs set in initialisation mode
    random_inputs: Callable[[np.random.Generator], Inputs]
    random_step: Callable[[np.random.Generator], float]
    params_b: dict[str, float]                  # another legal parameter set (another behaviour)
    not_settable: tuple[str, ...]               # outputs and calculated parameters
    fixed: tuple[str, ...]                      # fixed parameters (refused after initialisation)
    non_finite_inputs: tuple[tuple[str, float], ...]
    refused_pair: tuple[str, float, str, float]  # a legal and an illegal parameter value, set together
    forge_nan: tuple[str, float]                # a parameter value to find and replace in a serialised state
    forge_negative: tuple[str, float]           # a positive parameter's value, idem
    n_settable: int                             # parameters and inputs
    fmi: int = 2                                # FMI version of the FMU

    @property
    def key(self) -> str:
        return self.kind if self.fmi == 2 else f"{self.kind}_fmi3"


PLANT = Model(
    kind="plant", ident="rled_plant",
    outputs=("q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]", "u_hold[1]", "u_hold[2]",
             "u_applied[1]", "u_applied[2]", "q_m[1]", "q_m[2]", "I_m[1]", "I_m[2]"),
    calculated=("h_substep",),
    init_inputs=plant_init_inputs, random_inputs=plant_random_inputs, random_step=plant_random_step,
    params_b={"m_e": 1.0, "L[1]": 5.0e-3, "R[2]": 2.0, "K_PN[1]": 30.0, "q0[1]": 0.3, "q0[2]": 0.9, "h_max": 1e-5},
    not_settable=("q[1]", "u_hold[1]", "I_P[2]", "q[2]", "h_substep"),
    fixed=("m1", "q0[2]", "h_max"),
    non_finite_inputs=(("u_P[1]", math.inf), ("u_P[2]", math.nan), ("tau_dist[1]", -math.inf),
                       ("tau_dist[2]", math.nan)),
    refused_pair=("m1", 20.0, "m2", -1.0),
    forge_nan=("m1", 3.1), forge_negative=("L[2]", 6.24e-3 * 1.5),
    n_settable=4 + 23 + 4,   # inputs, the arm's parameters, the drive's
)

CONTROLLER = Model(
    kind="controller", ident="oya_controller",
    outputs=("u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]", "int_s_hat[1]", "int_s_hat[2]"),
    calculated=("gamma_s", "gamma_e", "gamma_I", "rho_Pm_hat", "Gamma_I[1]", "Gamma_I[2]", "h_lim_hat"),
    init_inputs=controller_init_inputs, random_inputs=controller_random_inputs,
    random_step=controller_random_step,
    params_b={"beta": 10.0, "u_bar[1]": 3.0, "u_bar[2]": -4.0, "m_e_hat": 2.5},
    not_settable=("u_P[1]", "u_P[2]", "s_hat[1]", "int_s_hat[2]", "gamma_s", "rho_Pm_hat", "Gamma_I[2]"),
    fixed=("beta", "gamma_e3", "R_hat[1]", "u_bar[2]"),
    non_finite_inputs=(("q[1]", math.inf), ("I_P[2]", math.nan), ("q_d[1]", -math.inf), ("q_d_dot[2]", math.nan)),
    refused_pair=("beta", 3.0, "gamma_0", -1.0),
    forge_nan=("m1_hat", 1.2345), forge_negative=("L_hat[2]", 5.2e-3 * 1.5),
    n_settable=8 + 39 + 3,   # inputs, the design's parameters, the drive's (delay_samples, u_max, strict_step)
)

# the FMI 3.0 FMUs: the same interface, plus the derivative inputs: the plant's 4 (der_k_u_P[i]), the
# controller's 12 (der_k_q[i], der_k_q_d[i])
PLANT3 = replace(PLANT, fmi=3, n_settable=4 + 23 + 4 + 4)
CONTROLLER3 = replace(CONTROLLER, fmi=3, n_settable=8 + 39 + 3 + 12)

MODELS = {m.key: m for m in (PLANT, CONTROLLER, PLANT3, CONTROLLER3)}
OTHER = {"plant": CONTROLLER, "controller": PLANT, "plant_fmi3": CONTROLLER3, "controller_fmi3": PLANT3}
LIB_FOLDER = {2: "linux64", 3: "x86_64-linux"}


@pytest.fixture(params=sorted(MODELS))
def model(request: pytest.FixtureRequest) -> Model:
    return MODELS[request.param]


# tests of one version's own functions: the `model` fixture over that version's models only
FMI2_ONLY = pytest.mark.parametrize("model", ["controller", "plant"], indirect=True)
FMI3_ONLY = pytest.mark.parametrize("model", ["controller_fmi3", "plant_fmi3"], indirect=True)


def fmu_path_of(m: Model) -> Path:
    name = f"{m.ident}.fmu" if m.fmi == 2 else f"{m.ident}_fmi3.fmu"
    path = ROOT / "dist" / name
    if not path.is_file():
        pytest.fail(f"{path} is missing: run ./build.sh first")
    return path


@pytest.fixture
def model_path(model: Model) -> Path:
    return fmu_path_of(model)


@pytest.fixture
def make_fmu(model: Model, make_fmu: MakeFmu) -> Iterator[MakeFmu]:
    """conftest's make_fmu for the FMI 2.0 models; for the FMI 3.0 ones the same with the FMI 3.0
    FMUs (make_fmu(kind, ...) loads the FMU of that kind in the test's FMI version)."""
    if model.fmi == 2:
        yield make_fmu
        return
    made: list[Fmu] = []

    def factory(kind: str, name: str | None = None, logging_on: bool = False) -> Fmu:
        f = load(fmu_path_of(MODELS[f"{kind}_fmi3"]), name or f"{kind}{len(made)}", logging_on=logging_on)
        made.append(f)
        return f

    yield factory
    for f in made:
        f.free()


@pytest.fixture
def model_md(model_path: Path):  # noqa: ANN201 (fmpy ModelDescription)
    return read_model_description(str(model_path))


@pytest.fixture
def raw_factory(model: Model, model_path: Path, tmp_path: Path) -> Iterator[Callable[..., Fmu]]:
    """raw_factory(name, guid=None, instantiate=True) -> Fmu of the model, all on one library."""
    yield from raw_instances(model_path, tmp_path / "unzipped")


# ================================================================ driving helpers

Seq = list[tuple[Inputs, float]]


def initialize(f: FmuLike, m: Model, params: dict[str, float] | None = None) -> Inputs:
    """Parameters, then initialisation mode with the model's initial inputs; returns them."""
    f.setup_experiment(0.0)
    if params:
        f.set(params)
    f.enter_initialization_mode()
    inputs = m.init_inputs(f)
    f.set(inputs)
    f.exit_initialization_mode()
    return inputs


def random_sequence(m: Model, seed: int, n: int) -> Seq:
    rng = np.random.default_rng(seed)
    return [(m.random_inputs(rng), m.random_step(rng)) for _ in range(n)]


def play(f: FmuLike, m: Model, t: float, seq: Seq) -> list[list[str]]:
    """Set each input set, read the outputs, step; the readings (and a final one) as exact hex."""
    out = []
    for inputs, h in seq:
        f.set(inputs)
        out.append([v.hex() for v in f.get(m.outputs)])
        f.do_step(t, h)
        t += h
    out.append([v.hex() for v in f.get(m.outputs)])
    return out


def prepared(f: FmuLike, m: Model, seed: int, params: dict[str, float] | None = None,
             n: int = 40) -> float:
    """Initialised (with params) and run through a random sequence; returns the time reached."""
    initialize(f, m, params)
    seq = random_sequence(m, seed, n)
    play(f, m, 0.0, seq)
    return sum(h for _, h in seq)


def serialized_state(f: FmuLike) -> bytes:
    state = f.get_fmu_state()
    try:
        return f.serialize_fmu_state(state)
    finally:
        f.free_fmu_state(state)


def shipped_library(fmu_path: Path, ident: str, dest: Path, fmi: int = 2) -> Path:
    folder = LIB_FOLDER[fmi]
    with zipfile.ZipFile(fmu_path) as z:
        z.extract(f"binaries/{folder}/{ident}.so", dest)
    return dest / "binaries" / folder / f"{ident}.so"


# ================================================================ (1) validation by other tools


def test_fmpy_validate_finds_no_problem(model_path: Path) -> None:
    assert validate_fmu(str(model_path)) == []


def run_fmutool_check(fmu: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(FMUTOOL), "-input", str(fmu), "-check"], capture_output=True, text=True,
                          timeout=120)


def test_fmutool_check_passes(model: Model, model_path: Path) -> None:
    res = run_fmutool_check(model_path)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert f"compliant with FMI-{model.fmi}.0" in out, out
    assert "No semantic error" in out, out
    assert "ERROR" not in out and "FATAL" not in out, out
    assert not re.search(r"^\s*(ERROR|WARNING)\b", out, re.M), out


def copy_with_xml(src: Path, dst: Path, edit: Callable[[str], str]) -> Path:
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for item in zi.infolist():
            data = zi.read(item.filename)
            if item.filename == "modelDescription.xml":
                new = edit(data.decode())
                assert new != data.decode(), "the mutation did not apply"
                data = new.encode()
            zo.writestr(item, data)
    return dst


XML_MUTATIONS = {
    2: {
        # a start value on the first calculated output
        "start_on_calculated_output": lambda s: re.sub(r'(causality="output"[^>]*initial="calculated">\s*<Real)',
                                                       r'\1 start="0.0"', s, count=1),
        # the first output left out of <ModelStructure><Outputs>
        "output_missing_in_structure": lambda s: re.sub(r"(<Outputs>\s*)<Unknown [^>]*/>", r"\1", s, count=1),
    },
    3: {
        "start_on_calculated_output": lambda s: re.sub(r'(<Float64 [^>]*causality="output"[^>]*initial="calculated")',
                                                       r'\1 start="0.0"', s, count=1),
        "output_missing_in_structure": lambda s: re.sub(r'<Output valueReference="\d+"[^>]*/>', "", s, count=1),
    },
}


@pytest.mark.parametrize("mutation", sorted(XML_MUTATIONS[2]))
def test_validators_reject_a_broken_copy(model: Model, model_path: Path, tmp_path: Path, mutation: str) -> None:
    """Negative control: both validators do fail on an FMU with one FMI rule broken."""
    broken = copy_with_xml(model_path, tmp_path / "broken.fmu", XML_MUTATIONS[model.fmi][mutation])
    assert validate_fmu(str(broken)) != []
    res = run_fmutool_check(broken)
    assert res.returncode != 0, res.stdout + res.stderr


# ================================================================ (2) the shared library


def test_library_depends_on_libc_and_libm_only(model: Model, model_path: Path, tmp_path: Path) -> None:
    so = shipped_library(model_path, model.ident, tmp_path, model.fmi)
    out = subprocess.run(["ldd", str(so)], capture_output=True, text=True, check=True).stdout
    libs = {line.split()[0] for line in out.splitlines() if line.strip()}
    assert libs, out
    allowed = ("linux-vdso.so", "libc.so", "libm.so", "ld-linux")
    extra = [lib for lib in libs if not any(Path(lib).name.startswith(a) for a in allowed)]
    assert extra == [], out
    assert any(lib.startswith("libm.so") for lib in libs)  # ldd did list real dependencies


def test_library_exports_only_fmi_symbols(model: Model, model_path: Path, tmp_path: Path) -> None:
    so = shipped_library(model_path, model.ident, tmp_path, model.fmi)
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                         check=True).stdout
    names = [line.split()[-1] for line in out.splitlines() if line.strip()]
    assert [n for n in names if not n.startswith(f"fmi{model.fmi}")] == [], out
    assert set(names) == required_functions(model.fmi)


def test_library_has_no_mutable_static_data(model: Model, model_path: Path, tmp_path: Path) -> None:
    """No writable global/static objects of ours (.data/.bss); only the C runtime's own."""
    so = shipped_library(model_path, model.ident, tmp_path, model.fmi)
    table = subprocess.run(["objdump", "-t", str(so)], capture_output=True, text=True, check=True).stdout
    crt = {"completed.0", "__dso_handle", "__TMC_END__"}
    mutable = []
    for line in table.splitlines():
        parts = line.split()
        if len(parts) >= 5 and " O " in line and parts[-3] in (".data", ".bss") and parts[-1] not in crt:
            mutable.append(parts[-1])
    assert mutable == [], f"mutable static objects: {mutable}"


# ================================================================ (3) instantiation


@FMI2_ONLY
def test_wrong_guid_fails_to_instantiate(raw_factory: Callable[..., Fmu], model: Model) -> None:
    raw = raw_factory("wrong_guid", guid="{00000000-0000-0000-0000-000000000000}", instantiate=False)
    with pytest.raises(Exception, match="instantiate"):
        raw.slave.instantiate(callbacks=raw.callbacks)
    assert raw.slave.component is None
    assert any("GUID" in m for m in raw.messages(min_status=3)), raw.log


@FMI2_ONLY
def test_model_exchange_refused(raw_factory: Callable[..., Fmu], model_md, model: Model) -> None:  # noqa: ANN001
    raw = raw_factory("me", instantiate=False)
    resource = (Path(raw.slave.unzipDirectory) / "resources").as_uri()
    comp = raw.slave.fmi2Instantiate(b"me", fmi2ModelExchange, model_md.guid.encode(), resource.encode(),
                                     ctypes.byref(raw.callbacks), 0, 0)
    assert comp is None
    assert any("co-simulation" in m for m in raw.messages(min_status=3)), raw.log
    # and the same call as co-simulation works (the refusal was about the type)
    comp = raw.slave.fmi2Instantiate(b"cs", fmi2CoSimulation, model_md.guid.encode(), resource.encode(),
                                     ctypes.byref(raw.callbacks), 0, 0)
    assert comp is not None
    raw.slave.fmi2FreeInstance(comp)


# ================================================================ (4) call sequence


@FMI2_ONLY
def test_illegal_call_sequences_are_errors_and_harmless(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind)
    s = f.slave
    out0 = model.outputs[0]
    # instantiated
    expect_error(f, lambda: f.get([out0]), "fmi2GetReal")
    expect_error(f, lambda: s.doStep(0.0, 1e-3), "fmi2DoStep")
    expect_error(f, s.exitInitializationMode, "fmi2ExitInitializationMode")
    expect_error(f, s.terminate, "fmi2Terminate")
    assert_logged(f, "fmi2DoStep", "illegal call sequence")
    # initialisation mode
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    expect_error(f, s.enterInitializationMode, "fmi2EnterInitializationMode")
    expect_error(f, lambda: s.doStep(0.0, 1e-3), "fmi2DoStep")
    expect_error(f, lambda: s.setupExperiment(startTime=0.0), "fmi2SetupExperiment")
    before = f.get(list(model.not_settable))
    for name in model.not_settable:
        expect_error(f, lambda: f.set({name: 1.0}), name, "cannot be set")
    assert f.get(list(model.not_settable)) == before
    f.set(model.init_inputs(f))
    s.exitInitializationMode()
    # stepComplete
    expect_error(f, s.exitInitializationMode, "fmi2ExitInitializationMode")
    expect_error(f, s.enterInitializationMode, "fmi2EnterInitializationMode")
    expect_error(f, lambda: s.setupExperiment(startTime=0.0), "fmi2SetupExperiment")
    for name in model.not_settable:
        expect_error(f, lambda: f.set({name: 1.0}), name)
    fixed_before = f.get(list(model.fixed))
    for name in model.fixed:
        expect_error(f, lambda: f.set({name: 3.0}), name, "fixed parameter")
    expect_error(f, lambda: s.doStep(0.5, 1e-3), "fmi2DoStep")  # not the FMU's time
    for h in (0.0, -1e-3, math.nan, math.inf):
        expect_error(f, lambda: s.doStep(0.0, h), "fmi2DoStep")
    # none of that disturbed the instance: it steps like one that saw only legal calls
    assert f.get(list(model.fixed)) == fixed_before
    start = {v.name: float(v.start) for v in f.variables("parameter")}
    assert fixed_before == [start[n] for n in model.fixed]
    g = make_fmu(model.kind)
    initialize(g, model)
    for x in (f, g):
        x.slave.doStep(0.0, 1e-4)
    assert f.get(model.outputs) == g.get(model.outputs)
    # terminated
    s.terminate()
    expect_error(f, lambda: s.doStep(1e-4, 1e-4), "fmi2DoStep")
    first_input = next(iter(model.init_inputs(g)))
    expect_error(f, lambda: f.set({first_input: 0.1}), "fmi2SetReal")
    expect_error(f, s.terminate, "fmi2Terminate")
    assert f.get(model.outputs) == g.get(model.outputs)  # fmi2GetReal is still allowed


@FMI2_ONLY
def test_null_instance_returns_error(make_fmu: MakeFmu, model: Model) -> None:
    s = make_fmu(model.kind).slave
    for call in (lambda: s.fmi2DoStep(None, 0.0, 1e-3, 1), lambda: s.fmi2EnterInitializationMode(None),
                 lambda: s.fmi2Reset(None)):
        with pytest.raises(Exception):
            call()


def test_invalid_step_size_refused(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind)
    initialize(f, model)
    for h in (0.0, -1e-3, math.nan, math.inf):
        with pytest.raises(Exception):
            f.do_step(0.0, h)
    assert_logged(f, "communicationStepSize")
    f.do_step(0.0, 1e-3)


def test_communication_point_checked_with_relative_tolerance(make_fmu: MakeFmu, model: Model) -> None:
    f, g = make_fmu(model.kind), make_fmu(model.kind)
    initialize(f, model)
    initialize(g, model)
    t = 0.0
    for _ in range(500):
        f.do_step(t, 1e-3)
        g.do_step(t, 1e-3)
        t += 1e-3
    for wrong in (t * (1 + 1e-8), t - 1e-3, t + 1e-3, math.nan):
        with pytest.raises(Exception):
            f.do_step(wrong, 1e-3)
    assert_logged(f, "currentCommunicationPoint")
    f.do_step(t * (1 + 1e-10), 1e-3)  # e.g. a master counting integer nanoseconds
    g.do_step(t, 1e-3)
    assert f.get(model.outputs) == g.get(model.outputs)
    nanoseconds = round((t + 1e-3) * 1e9)
    f.do_step(nanoseconds * 1e-9, 1e-3)


# ================================================================ (5) refused values


def test_refused_set_changes_nothing(make_fmu: MakeFmu, model: Model) -> None:
    good, good_value, bad, bad_value = model.refused_pair
    f = make_fmu(model.kind)
    start = f.start_values()
    assert start[good] != good_value
    with pytest.raises(Exception):
        f.set({good: good_value, bad: bad_value})
    assert_logged(f, bad)
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    assert f.get([good, bad]) == [start[good], start[bad]]


@pytest.mark.parametrize("case", range(4))
def test_non_finite_input_refused(make_fmu: MakeFmu, model: Model, case: int) -> None:
    name, value = model.non_finite_inputs[case]
    f = make_fmu(model.kind)
    initialize(f, model)
    f.do_step(0.0, 1e-3)
    before = f.get([*model.outputs, name])
    with pytest.raises(Exception):
        f.set({name: value})
    assert_logged(f, name, "not finite")
    assert f.get([*model.outputs, name]) == before
    f.do_step(1e-3, 1e-3)  # still usable
    assert np.isfinite(f.get(model.outputs)).all()


def test_nan_and_inf_are_refused_for_every_parameter_and_input(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind)
    settable = [v.name for v in f.variables() if v.causality in ("parameter", "input")]
    inputs = [v.name for v in f.variables("input")]
    assert len(settable) == model.n_settable
    for name in settable:
        for bad in (math.nan, math.inf):
            expect_error(f, lambda: f.set({name: bad}), name)
    initialize(f, model)
    for name in inputs:
        expect_error(f, lambda: f.set({name: math.nan}), name)
    # all or nothing: a good value next to a refused one is not taken either
    out0 = f.get(model.outputs)
    (in0,) = f.get([inputs[0]])
    expect_error(f, lambda: f.set_real([f.vr[inputs[0]], f.vr[inputs[1]]], [in0 + 0.5, math.nan]), inputs[1])
    assert f.get([inputs[0]]) == [in0]
    assert f.get(model.outputs) == out0


# ================================================================ (6) reset, logging


def init_outputs_and_run(f: FmuLike, m: Model, seq: Seq) -> tuple[list[float], list[list[str]]]:
    """From instantiated (or reset) with start values: outputs and calculated parameters in
    initialisation mode and after it, then a run."""
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    init_out = f.get([*m.outputs, *m.calculated])
    f.set(m.init_inputs(f))
    f.exit_initialization_mode()
    return init_out + f.get(m.calculated), play(f, m, 0.0, seq)


@pytest.mark.parametrize("terminated", [False, True], ids=["from_stepComplete", "from_terminated"])
def test_reset_returns_to_start_values(make_fmu: MakeFmu, model: Model, terminated: bool) -> None:
    """fmi2Reset after a run with other parameters: the instance behaves exactly like a new one."""
    seq = random_sequence(model, 32, 30)
    fresh_init, fresh_traj = init_outputs_and_run(make_fmu(model.kind), model, seq)
    f = make_fmu(model.kind)
    settable = [v.name for v in f.variables() if v.causality in ("parameter", "input")]
    start = {v.name: float(v.start) for v in f.variables() if v.name in settable}
    prepared(f, model, 31, model.params_b, n=60)
    f.set(model.random_inputs(np.random.default_rng(33)))
    if terminated:
        f.terminate()
    f.reset()
    expect_error(f, lambda: f.get([model.outputs[0]]), "fmi2GetReal")  # instantiated again
    f.setup_experiment(0.0)
    f.enter_initialization_mode()
    assert dict(zip(settable, f.get(settable))) == start
    f.reset()  # reset from initialisation mode too
    init_out, traj = init_outputs_and_run(f, model, seq)
    assert init_out == fresh_init
    assert traj == fresh_traj  # time restarts at 0, the state is the initial one


def test_log_categories_and_call_trace(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind, logging_on=True)
    # loggingOn turns on every category except the call trace, which is asked for by name
    f.setup_experiment(0.0)
    assert not any(r.category == "logCalls" for r in f.log)
    f.reset()
    assert any(r.category == "logEvents" and "reset" in r.message for r in f.log)
    f.set_debug_logging(True, ["logCalls"])
    initialize(f, model)
    f.do_step(0.0, 1e-3)
    calls = [r.message for r in f.log if r.category == "logCalls"]
    for fn in ("fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2DoStep"):
        assert any(fmi_word(f, fn) in m for m in calls), f"{fn} not traced: {calls}"
    f.set_debug_logging(False, ["logCalls"])
    n = len(f.log)
    f.do_step(1e-3, 1e-3)
    assert not any(r.category == "logCalls" for r in f.log[n:])
    with pytest.raises(Exception):
        f.set_debug_logging(True, ["noSuchCategory"])
    assert_logged(f, "noSuchCategory")


# ================================================================ (7) FMU state


def test_get_set_fmu_state_repeats_bitwise(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind)
    t_saved = prepared(f, model, 1, model.params_b)
    saved_out = f.get(model.outputs)
    state = f.get_fmu_state()
    seq = random_sequence(model, 2, 60)
    first = play(f, model, t_saved, seq)
    f.set_fmu_state(state)
    assert f.get(model.outputs) == saved_out
    second = play(f, model, t_saved, seq)
    assert first == second
    assert first[0] != first[-1]  # it moved
    # the saved state is reusable and a stale time is refused after a restore
    f.set_fmu_state(state)
    with pytest.raises(Exception):
        f.do_step(t_saved + sum(h for _, h in seq), 1e-4)
    assert_logged(f, "currentCommunicationPoint")
    assert play(f, model, t_saved, seq[:9])[:9] == first[:9]  # the 9th reading: after 8 steps and new inputs
    f.free_fmu_state(state)


CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
from harness.system.fmu import load
job = json.loads(sys.stdin.read())
f = load(job["fmu"], "fresh_process")   # FMI 2.0 or 3.0
state = f.deserialize_fmu_state(bytes.fromhex(job["bytes"]))
f.set_fmu_state(state)
res = {"restored": [v.hex() for v in f.get(job["outputs"])], "traj": []}
t = job["t"]
for inputs, h in job["seq"]:
    f.set(inputs)
    res["traj"].append([v.hex() for v in f.get(job["outputs"])])
    f.do_step(t, h)
    t += h
res["traj"].append([v.hex() for v in f.get(job["outputs"])])
res["params"] = [v.hex() for v in f.get(job["params"])]
f.free_fmu_state(state)
f.free()
sys.stdout.write(json.dumps(res))
"""


def test_serialized_state_restores_bitwise_in_a_fresh_process(make_fmu: MakeFmu, model: Model,
                                                              model_path: Path) -> None:
    f = make_fmu(model.kind)
    t_saved = prepared(f, model, 3, model.params_b)
    blob = serialized_state(f)
    restored = [v.hex() for v in f.get(model.outputs)]
    seq = random_sequence(model, 4, 60)
    here = play(f, model, t_saved, seq)
    params = [*model.params_b, *model.calculated]
    payload = json.dumps({"fmu": str(model_path), "bytes": blob.hex(), "t": t_saved, "seq": seq,
                          "outputs": model.outputs, "params": params, "fmi": model.fmi})
    res = subprocess.run([sys.executable, "-c", CHILD, str(ROOT)], input=payload, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    there = json.loads(res.stdout)
    assert there["restored"] == restored
    assert there["traj"] == here
    # the parameters (params_b) and the calculated parameters came with the state
    assert there["params"] == [v.hex() for v in f.get(params)]
    assert there["params"][:len(model.params_b)] == [float(v).hex() for v in model.params_b.values()]


def test_serialized_state_restores_in_process(make_fmu: MakeFmu, model: Model) -> None:
    """Deserialised into another instance of this process (as a master's checkpoint would)."""
    a, b = make_fmu(model.kind, name="a"), make_fmu(model.kind, name="b")
    t_saved = prepared(a, model, 5)
    blob = serialized_state(a)
    seq = random_sequence(model, 6, 50)
    here = play(a, model, t_saved, seq)
    state = b.deserialize_fmu_state(blob)
    b.set_fmu_state(state)
    assert play(b, model, t_saved, seq) == here
    b.free_fmu_state(state)


def fnv1a64(data: bytes) -> int:
    h = 1469598103934665603
    for byte in data:
        h = ((h ^ byte) * 1099511628211) & 0xFFFFFFFFFFFFFFFF
    return h


def forged(blob: bytes, old: float, new: float) -> bytes:
    """Replace the one stored double `old` by `new` and fix the trailing FNV-1a checksum (the
    documented layout), so that only the FMU's own validation of the values can refuse it."""
    key = struct.pack("<d", old)
    assert blob.count(key) == 1
    body = blob[:-8].replace(key, struct.pack("<d", new))
    return body + struct.pack("<Q", fnv1a64(body))


def corruptions(blob: bytes, m: Model) -> dict[str, bytes]:
    mid = len(blob) // 2
    return {
        "flipped_byte": blob[:mid] + bytes([blob[mid] ^ 0x01]) + blob[mid + 1:],
        "truncated": blob[:-8],
        "one_byte_short": blob[:-1],
        "one_byte_long": blob + b"\0",
        "single_byte": b"\0",
        "forged_nan": forged(blob, m.forge_nan[1], math.nan),
        "forged_negative": forged(blob, m.forge_negative[1], -1.0),
    }


def test_corrupted_serialized_states_are_refused(make_fmu: MakeFmu, model: Model) -> None:
    f = make_fmu(model.kind)
    t_saved = prepared(f, model, 7, dict([model.forge_nan, model.forge_negative]), n=20)
    blob = serialized_state(f)
    good = f.deserialize_fmu_state(blob)
    seq = random_sequence(model, 8, 10)
    after = play(f, model, t_saved, seq)
    other = make_fmu(OTHER[model.kind].kind)
    initialize(other, OTHER[model.kind])
    bad_inputs = corruptions(blob, model) | {"other_fmu_state": serialized_state(other)}
    for name, data in bad_inputs.items():
        n_err = len(f.messages(min_status=3))
        with pytest.raises(Exception):
            f.deserialize_fmu_state(data, good)  # into the existing state: must not spoil it
        assert len(f.messages(min_status=3)) > n_err, f"{name}: refused without a message"
    assert any("checksum" in m for m in f.messages(min_status=3))
    assert any(mentions(m, model.forge_nan[0]) for m in f.messages(min_status=3))
    assert any(mentions(m, model.forge_negative[0]) for m in f.messages(min_status=3))
    # the instance and the earlier good state survived the refusals
    f.set_fmu_state(good)
    assert play(f, model, t_saved, seq) == after
    f.free_fmu_state(good)


# ================================================================ (8) two instances


def test_two_instances_interleaved_equal_each_alone(raw_factory: Callable[..., Fmu], model: Model) -> None:
    """Two instances of the SAME loaded library (other parameters), calls interleaved, give
    exactly what each gives alone."""
    seq_a, seq_b = random_sequence(model, 5, 50), random_sequence(model, 6, 50)
    a_alone = raw_factory("a_alone")
    initialize(a_alone, model)
    a_ref = play(a_alone, model, 0.0, seq_a)
    b_alone = raw_factory("b_alone")
    initialize(b_alone, model, model.params_b)
    b_ref = play(b_alone, model, 0.0, seq_b)
    assert a_ref != b_ref
    a, b = raw_factory("a"), raw_factory("b")
    # one library, two instances: the same loaded function
    do_step = f"fmi{model.fmi}DoStep"
    assert ctypes.cast(getattr(a.slave.dll, do_step), ctypes.c_void_p).value == \
        ctypes.cast(getattr(b.slave.dll, do_step), ctypes.c_void_p).value
    # initialise in an interleaved order too: B's parameters must not leak into A
    a.setup_experiment(0.0)
    b.setup_experiment(0.0)
    b.set(model.params_b)
    a.enter_initialization_mode()
    b.enter_initialization_mode()
    ib, ia = model.init_inputs(b), model.init_inputs(a)
    b.set(ib)
    a.set(ia)
    b.exit_initialization_mode()
    a.exit_initialization_mode()
    rows_a, rows_b, ta, tb = [], [], 0.0, 0.0
    for (va, ha), (vb, hb) in zip(seq_a, seq_b):
        a.set(va)
        b.set(vb)
        rows_b.append([v.hex() for v in b.get(model.outputs)])
        rows_a.append([v.hex() for v in a.get(model.outputs)])
        b.do_step(tb, hb)
        a.do_step(ta, ha)
        ta, tb = ta + ha, tb + hb
    rows_a.append([v.hex() for v in a.get(model.outputs)])
    rows_b.append([v.hex() for v in b.get(model.outputs)])
    assert rows_a == a_ref
    assert rows_b == b_ref


# ================================================================ (9) FMI 3.0's own


@FMI3_ONLY
def test_fmi3_instantiation_refusals(raw_factory: Callable[..., Fmu], model: Model, model_md) -> None:  # noqa: ANN001
    """A wrong token, event mode, intermediate variables, model exchange: NULL and a reason."""
    cases = {
        "wrong_token": ({"guid": "{00000000-0000-0000-0000-000000000000}"}, {}, "GUID"),
        "event_mode": ({}, {"eventModeUsed": True}, "eventModeUsed"),
        "intermediate": ({}, {"requiredIntermediateVariables": [0]}, "intermediate"),
    }
    for name, (load_kw, inst_kw, word) in cases.items():
        f = raw_factory(name, instantiate=False, **load_kw)
        with pytest.raises(Exception, match="instantiate"):
            f.instantiate(**inst_kw)
        assert not f.instantiated
        assert any(word in m for m in f.messages(min_status=3)), (name, f.log)
    f = raw_factory("me", instantiate=False)
    s = f.slave
    comp = s.fmi3InstantiateModelExchange(b"me", model_md.guid.encode(), b"", False, False, None, f.callbacks)
    assert not comp
    assert any("co-simulation" in m for m in f.messages(min_status=3)), f.log
    f.instantiate()  # and co-simulation works


@FMI3_ONLY
def test_fmi3_call_sequence(make_fmu: MakeFmu, model: Model) -> None:
    """Configuration mode (no structural parameters: nothing settable there), initialisation with
    the experiment's times, step mode with fmi3DoStep's out-arguments, the independent variable,
    and the event-mode functions refused (hasEventMode="false")."""
    f = make_fmu(model.kind)
    s = f.slave
    param = next(iter(model.params_b))
    expect_error(f, lambda: f.get([model.outputs[0]]), "fmi3GetFloat64")
    expect_error(f, lambda: s.doStep(0.0, 1e-3), "fmi3DoStep")
    s.fmi3EnterConfigurationMode(s.component)
    expect_error(f, lambda: f.set({param: model.params_b[param]}), "fmi3SetFloat64", "configurationMode")
    expect_error(f, lambda: s.enterInitializationMode(startTime=0.0), "fmi3EnterInitializationMode")
    s.fmi3ExitConfigurationMode(s.component)
    expect_error(f, lambda: s.fmi3ExitConfigurationMode(s.component), "fmi3ExitConfigurationMode")
    expect_error(f, lambda: s.enterInitializationMode(startTime=1.0, stopTime=0.5), "fmi3EnterInitializationMode")
    s.enterInitializationMode(startTime=0.25, stopTime=1.0)  # the refused call changed nothing
    f.set(model.init_inputs(f))
    s.exitInitializationMode()
    assert f.get(["time"]) == [0.25]
    expect_error(f, lambda: f.set({"time": 0.5}), "time", "cannot be set")
    expect_error(f, lambda: s.fmi3EnterConfigurationMode(s.component), "fmi3EnterConfigurationMode")
    expect_error(f, s.enterStepMode, "fmi3EnterStepMode")
    expect_error(f, s.enterEventMode, "fmi3EnterEventMode")
    assert s.doStep(0.25, 1e-3) == (False, False, False, 0.25 + 1e-3)
    assert f.get(["time"]) == [0.25 + 1e-3]
    with pytest.raises(Exception):
        s.doStep(0.25 + 1e-3, -1.0)
    assert_logged(f, "fmi3DoStep", "communicationStepSize")
    for call in (lambda: s.fmi3DoStep(None, 0.0, 1e-3, True, None, None, None, None),
                 lambda: s.fmi3EnterInitializationMode(None, False, 0.0, 0.0, False, 0.0),
                 lambda: s.fmi3Reset(None)):
        with pytest.raises(Exception):
            call()


def run_both_versions(model2_: Model, seed: int, derivatives: bool) -> tuple[list, list]:
    """One random sequence through the FMI 2.0 and the FMI 3.0 FMU of a model: the readings (hex).
    With derivatives (controller): random orders 1-3 on q[i], q_d[i] before each step, through
    fmi2SetRealInputDerivatives in 2.0 and the der_k_* inputs in 3.0."""
    m3 = MODELS[f"{model2_.kind}_fmi3"]
    f2 = load(fmu_path_of(model2_), "v2")
    f3 = load(fmu_path_of(m3), "v3")
    try:
        rng = np.random.default_rng(seed + 1000)
        seq = random_sequence(model2_, seed, 40)
        out = []
        for f, m in ((f2, model2_), (f3, m3)):
            initialize(f, m)
            rows, t = [], 0.0
            rng = np.random.default_rng(seed + 1000)
            for inputs, h in seq:
                f.set(inputs)
                if derivatives:
                    ders = {(base, i, k): float(rng.normal(0.0, 10.0 ** (1 - k)))
                            for base in ("q", "q_d") for i in (1, 2) for k in (1, 2, 3)}
                    if m.fmi == 2:
                        f.slave.setRealInputDerivatives([f.vr[f"{b}[{i}]"] for b, i, _ in ders],
                                                        [k for _, _, k in ders], list(ders.values()))
                    else:
                        f.set({f"der_{k}_{b}[{i}]": v for (b, i, k), v in ders.items()})
                rows.append([v.hex() for v in f.get(m.outputs)])
                f.do_step(t, h)
                t += h
            rows.append([v.hex() for v in f.get(m.outputs)])
            out.append(rows)
        return out[0], out[1]
    finally:
        f2.free()
        f3.free()


@pytest.mark.parametrize("kind", ["plant", "controller"])
def test_fmi3_fmu_steps_bitwise_like_the_fmi2_fmu(kind: str) -> None:
    a, b = run_both_versions(MODELS[kind], 11, derivatives=False)
    assert a == b
    assert a[0] != a[-1]


def test_fmi3_derivative_inputs_act_like_fmi2_input_derivatives() -> None:
    """FMI 3.0 co-simulation has no input derivatives: the controller's der_k_q[i], der_k_q_d[i]
    inputs carry them, bitwise what fmi2SetRealInputDerivatives gives; and they do change the step."""
    a, b = run_both_versions(MODELS["controller"], 12, derivatives=True)
    assert a == b
    held, _ = run_both_versions(MODELS["controller"], 12, derivatives=False)
    assert held != a
