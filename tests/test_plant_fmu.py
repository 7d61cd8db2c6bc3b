"""The plant FMU (dist/rled_plant.fmu) as an FMI 2.0 co-simulation importer sees it.

Acceptance items of the plant issue: validation by two independent tools, rest under the holding
voltage, open-loop accuracy against an independent stiff solution of the textbook model, FMU state
save/restore (in process and through serialisation into a fresh process), independence of two
instances, refusal of every bad input with a log message naming what is wrong, the FMI call
sequence, and the shared library's dependencies and exports.
"""
from __future__ import annotations

import ctypes
import json
import math
import struct
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol, Sequence

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2CoSimulation,
                       fmi2ModelExchange)
from fmpy.fmi2 import calloc as fmpy_calloc, free as fmpy_free
from fmpy.validation import validate_fmu
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from textbook import PAPER_TRUE, TextbookArm  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FMUTOOL = ROOT / ".venv" / "bin" / "fmutool"

STATE = ["q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]"]
OUTPUTS = STATE + ["u_hold[1]", "u_hold[2]"]
Q0_PAPER = np.radians([65.0, -40.0])   # Section IV, q(0)
STEP_V = np.array([5.0, -3.0])         # voltage step on top of u_hold: ~14 deg on joint 1 in 1 s
HORIZON = 1.0
CHECKPOINTS = np.linspace(0.0, HORIZON, 21)
RTOL_TRAJ = 1e-6


class FmuLike(Protocol):
    slave: FMU2Slave

    def get(self, names: Sequence[str]) -> list[float]: ...

    def set(self, values: dict[str, float]) -> None: ...

    def messages(self, min_status: int = 0) -> list[str]: ...


# ---------------------------------------------------------------- raw instances (own callbacks)


@dataclass
class Raw:
    """An FMU2Slave on an unzip directory chosen by the test (several instances can share one
    loaded library, which harness.fmu.load does not do: it unzips every instance separately)."""

    slave: FMU2Slave
    vr: dict[str, int]
    log: list[tuple[int, str, str]] = field(default_factory=list)
    callbacks: fmi2CallbackFunctions | None = None
    instantiated: bool = False

    def get(self, names: Sequence[str]) -> list[float]:
        return list(self.slave.getReal([self.vr[n] for n in names]))

    def set(self, values: dict[str, float]) -> None:
        self.slave.setReal([self.vr[n] for n in values], [float(v) for v in values.values()])

    def messages(self, min_status: int = 0) -> list[str]:
        return [m for s, _, m in self.log if s >= min_status]

    def free(self) -> None:
        if self.instantiated:
            self.slave.freeInstance()  # also unloads the library once
        else:
            self.slave.freeLibrary()


def make_callbacks(log: list[tuple[int, str, str]]) -> fmi2CallbackFunctions:
    def logger(env, name, status, category, message):  # noqa: ANN001 (ctypes callback)
        log.append((int(status), (category or b"").decode(), (message or b"").decode().replace("%%", "%")))

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy_calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy_free)
    return cb


@pytest.fixture(scope="module")
def plant_md(plant_path: Path):  # noqa: ANN201 (fmpy ModelDescription)
    return read_model_description(str(plant_path))


@pytest.fixture
def raw_factory(plant_path: Path, plant_md, tmp_path: Path) -> Iterator[Callable[..., Raw]]:  # noqa: ANN001
    """raw_factory(name, guid=None, instantiate=True) -> Raw, all sharing one unzip directory."""
    unzip = Path(extract(str(plant_path), unzipdir=str(tmp_path / "unzipped")))
    made: list[Raw] = []

    def factory(name: str, guid: str | None = None, instantiate: bool = True) -> Raw:
        slave = FMU2Slave(guid=guid or plant_md.guid, unzipDirectory=str(unzip),
                          modelIdentifier=plant_md.coSimulation.modelIdentifier, instanceName=name)
        raw = Raw(slave=slave, vr={v.name: v.valueReference for v in plant_md.modelVariables})
        raw.callbacks = make_callbacks(raw.log)
        made.append(raw)
        if instantiate:
            slave.instantiate(callbacks=raw.callbacks)
            raw.instantiated = True
        return raw

    yield factory
    for raw in made:
        raw.free()


# ---------------------------------------------------------------- stepping helpers


def initialize(f: FmuLike, params: dict[str, float] | None = None,
               dv: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """Set parameters, read u_hold in initialisation mode, apply u_P = u_hold + dv; returns u_hold."""
    f.slave.setupExperiment(startTime=0.0)
    if params:
        f.set(params)
    f.slave.enterInitializationMode()
    u_hold = np.array(f.get(["u_hold[1]", "u_hold[2]"]))
    f.set({"u_P[1]": u_hold[0] + dv[0], "u_P[2]": u_hold[1] + dv[1]})
    f.slave.exitInitializationMode()
    return u_hold


def state_of(f: FmuLike) -> np.ndarray:
    return np.array(f.get(STATE))


def run_segments(f: FmuLike, segments: Sequence[Sequence[float]], t: float = 0.0) -> np.ndarray:
    """Step through each segment's step sizes; the state at the start and after each segment."""
    out = [state_of(f)]
    for seg in segments:
        for h in seg:
            f.slave.doStep(t, h)
            t += h
        out.append(state_of(f))
    return np.array(out)


def advance(f: FmuLike, steps: Sequence[float], t: float = 0.0) -> float:
    """Step through `steps` from t; returns the new communication point (summed like a master)."""
    for h in steps:
        f.slave.doStep(t, h)
        t += h
    return t


def fixed_segments(h: float, checkpoints: np.ndarray) -> list[list[float]]:
    return [[h] * round((b - a) / h) for a, b in zip(checkpoints[:-1], checkpoints[1:])]


# From below a microsecond to milliseconds, in an irregular order; clipped to hit the checkpoints.
VARIABLE_CYCLE = [1e-3, 3.3e-6, 2.7e-4, 1e-6, 7.9e-4, 4.1e-5, 1.3e-7, 5e-4, 1.7e-5, 2e-3, 6.1e-5]


def variable_segments(checkpoints: np.ndarray) -> list[list[float]]:
    segs, k, t = [], 0, float(checkpoints[0])
    for tc in checkpoints[1:]:
        seg = []
        while tc - t > 1e-13:
            h = min(VARIABLE_CYCLE[k % len(VARIABLE_CYCLE)], tc - t)
            seg.append(h)
            t += h
            k += 1
        segs.append(seg)
    return segs


def traj_hex(f: FmuLike, steps: Sequence[float], t: float) -> list[list[str]]:
    """Outputs after every step, as exact hex strings (for bitwise comparisons)."""
    out = []
    for h in steps:
        f.slave.doStep(t, h)
        t += h
        out.append([v.hex() for v in f.get(OUTPUTS)])
    return out


def assert_logged(f: FmuLike, *words: str) -> None:
    errors = f.messages(min_status=3)
    assert any(all(w in m for w in words) for m in errors), f"no error message with {words}: {errors}"


# ---------------------------------------------------------------- the independent reference


def textbook_reference(checkpoints: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Radau (rtol 1e-10) on the textbook model from rest at q0 under u_hold + dv, restarted at each
    checkpoint so that every compared value is a step end point, not dense output."""
    arm = TextbookArm(PAPER_TRUE)
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]]) * i0 + dv
    tau = np.zeros(2)
    x = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    out = [x]
    for a, b in zip(checkpoints[:-1], checkpoints[1:]):
        sol = solve_ivp(lambda _t, y: arm.rhs(y, u, tau), (a, b), x, method="Radau",
                        rtol=1e-10, atol=1e-14)
        assert sol.success, sol.message
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return textbook_reference(CHECKPOINTS, STEP_V)


# ================================================================ (1) validation


def test_fmpy_validate_fmu_finds_no_problem(plant_path: Path) -> None:
    assert validate_fmu(str(plant_path)) == []


def run_fmutool_check(fmu: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(FMUTOOL), "-input", str(fmu), "-check"], capture_output=True, text=True,
                          timeout=120)


def test_fmutool_check_passes(plant_path: Path) -> None:
    res = run_fmutool_check(plant_path)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out
    assert "compliant with FMI-2.0" in out, out
    assert "No semantic error" in out, out
    assert "ERROR" not in out and "FATAL" not in out, out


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
    "start_on_calculated_output": lambda s: s.replace('<Real unit="rad" displayUnit="deg"/>',
                                                      '<Real unit="rad" displayUnit="deg" start="0.0"/>', 1),
    "output_missing_in_structure": lambda s: s.replace('<Unknown index="5" dependencies=""/>', "", 1),
}


@pytest.mark.parametrize("mutation", sorted(XML_MUTATIONS))
def test_validators_reject_a_broken_copy(plant_path: Path, tmp_path: Path, mutation: str) -> None:
    """Negative control: both validators do fail on an FMU with one FMI rule broken."""
    broken = copy_with_xml(plant_path, tmp_path / "broken.fmu", XML_MUTATIONS[mutation])
    assert validate_fmu(str(broken)) != []
    res = run_fmutool_check(broken)
    assert res.returncode != 0, res.stdout + res.stderr


# ================================================================ (2) at rest under u_hold


@pytest.mark.parametrize("q0", [Q0_PAPER, np.array([-0.4, 1.9]), np.array([2.5, -2.2])],
                         ids=["paper", "other", "far"])
def test_held_at_rest_by_u_hold(make_fmu: Callable[..., FmuLike], q0: np.ndarray) -> None:
    f = make_fmu("plant")
    u_hold = initialize(f, {"q0[1]": q0[0], "q0[2]": q0[1]})
    arm = TextbookArm(PAPER_TRUE)
    r = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]])
    np.testing.assert_allclose(u_hold, r * arm.holding_current(q0), rtol=1e-12)
    end = run_segments(f, [[1e-3] * 1000])[-1]
    assert np.abs(end[:2] - q0).max() < 1e-9, f"q(1 s) - q0 = {end[:2] - q0}"
    assert np.abs(end[2:4]).max() < 1e-8
    np.testing.assert_allclose(end[4:], arm.holding_current(q0), rtol=1e-12)


# ================================================================ (3) open-loop accuracy


def assert_matches_reference(got: np.ndarray, ref: np.ndarray, what: str) -> None:
    """Each state component within RTOL_TRAJ of its range of motion (stricter than relative to
    the value itself: q1 moves 0.24 rad about 1.1 rad)."""
    motion = np.abs(ref - ref[0]).max(axis=0)
    assert (motion > 0).all()
    err = np.abs(got - ref).max(axis=0)
    bad = {STATE[i]: float(err[i] / motion[i]) for i in range(6) if err[i] > RTOL_TRAJ * motion[i]}
    assert not bad, f"{what}: relative error above {RTOL_TRAJ}: {bad}"


# The 1e-6 s case runs the full 1 s too (1e6 fmpy calls take about 1.5 s here; the brief allowed a
# shorter horizon if that were too slow, it is not).
@pytest.mark.parametrize("h", [1e-6, 1e-5, 1e-4, 1e-3, "variable"])
def test_open_loop_matches_independent_stiff_solution(make_fmu: Callable[..., FmuLike],
                                                     reference: np.ndarray, h: float | str) -> None:
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    segments = variable_segments(CHECKPOINTS) if h == "variable" else fixed_segments(float(h), CHECKPOINTS)
    if h == "variable":
        sizes = [s for seg in segments for s in seg]
        assert min(sizes) < 1e-6 and max(sizes) >= 1e-3 and len(set(sizes)) > 10
    got = run_segments(f, segments)
    assert_matches_reference(got, reference, f"communication step {h}")
    # and the arm did move noticeably (the comparison is not between two resting states)
    assert abs(reference[-1][0] - reference[0][0]) > 0.1


def test_reference_is_sensitive_to_a_small_model_change(reference: np.ndarray) -> None:
    """Negative control: the accuracy check rejects a tip mass off by 1e-4 relative."""
    heavier = dict(PAPER_TRUE, m_e=PAPER_TRUE["m_e"] * (1 + 1e-4))
    arm = TextbookArm(heavier)
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([heavier["R[1]"], heavier["R[2]"]]) * i0 + STEP_V
    x0 = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    sol = solve_ivp(lambda _t, y: arm.rhs(y, u, np.zeros(2)), (0.0, HORIZON), x0, method="Radau",
                    rtol=1e-8, atol=1e-12, t_eval=CHECKPOINTS)
    with pytest.raises(AssertionError):
        assert_matches_reference(sol.y.T, reference, "heavier plant")


# h_max * R / L = 3.85 (h_max at its maximum), 3.0 (a small but legal inductance), and motors whose
# electromechanical mode (sqrt(K_e K_PN / (L rho_Pm)), about 4e3 /s) is ten times faster than R/L:
# with the armature's L/R alone bounding the sub-step, RK4 returned OK off by 1.4e-6 of the state's scale
# after the first step (measured)
@pytest.mark.parametrize("params,h", [({"h_max": 1e-2}, 1e-2), ({"L[1]": 1.6e-5}, 2e-5),
                                      ({"h_max": 1e-2, "J[1]": 0.0, "J[2]": 0.0, "K_e[1]": 500.0,
                                        "K_PN[1]": 500.0, "K_e[2]": 500.0, "K_PN[2]": 500.0}, 1e-3)],
                         ids=["largest_h_max", "small_L", "fast_motors"])
def test_legal_parameters_never_give_unstable_integration(make_fmu: Callable[..., FmuLike],
                                                          params: dict[str, float], h: float) -> None:
    """Every value the model description allows must give either an accurate result or an
    error, never fmi2OK with garbage: explicit RK4 is unstable for h_max * R / L > 2.78."""
    p = dict(PAPER_TRUE, **{k: v for k, v in params.items() if k in PAPER_TRUE})
    arm = TextbookArm(p)
    f = make_fmu("plant")
    try:
        initialize(f, params, dv=STEP_V)
    except Exception:
        assert_logged(f, next(iter(params)))
        return
    i0 = arm.holding_current(Q0_PAPER)
    u = np.array([p["R[1]"], p["R[2]"]]) * i0 + STEP_V
    x = np.concatenate([Q0_PAPER, [0.0, 0.0], i0])
    t = 0.0
    for _ in range(20):
        try:
            f.slave.doStep(t, h)
        except Exception:
            assert f.messages(min_status=3)
            return
        sol = solve_ivp(lambda _t, y: arm.rhs(y, u, np.zeros(2)), (t, t + h), x, method="Radau",
                        rtol=1e-10, atol=1e-14)
        x, t = sol.y[:, -1], t + h
        got = state_of(f)
        scale = np.maximum(np.abs(x), 1.0)
        assert (np.abs(got - x) <= 1e-6 * scale).all(), (
            f"{params}: fmi2DoStep returned OK at t = {t} with a state off by {np.abs(got - x) / scale}")


@pytest.mark.parametrize("params", [{}, {"h_max": 1e-2}, {"h_max": 1e-2, "J[1]": 0.0, "J[2]": 0.0, "K_e[1]": 500.0,
                                                          "K_PN[1]": 500.0, "K_e[2]": 500.0, "K_PN[2]": 500.0}],
                         ids=["paper", "paper_largest_h_max", "fast_motors"])
def test_the_substep_bound_by_hand(make_fmu: Callable[..., FmuLike], params: dict[str, float]) -> None:
    """h_substep = min(h_max, 0.05 / max_i(R/L, sqrt(K_e K_PN / (L rho_Pm)))), rho_Pm of the
    textbook arm's inertia matrix on a dense q2 grid."""
    p = dict(PAPER_TRUE, **{k: v for k, v in params.items() if k in PAPER_TRUE})
    arm = TextbookArm(p)
    rho = min(np.linalg.eigvalsh(arm.mass(np.array([0.0, q2])))[0] for q2 in np.linspace(0, 2 * np.pi, 3601))
    rate = max(max(p[f"R[{i}]"] / p[f"L[{i}]"], np.sqrt(p[f"K_e[{i}]"] * p[f"K_PN[{i}]"] / (p[f"L[{i}]"] * rho)))
               for i in (1, 2))
    want = min(params.get("h_max", 1e-4), 0.05 / rate)
    f = make_fmu("plant")
    initialize(f, params)
    assert f.get(["h_substep"])[0] == pytest.approx(want, rel=1e-4)


# ================================================================ (4) FMU state


def test_get_set_fmu_state_repeats_bitwise(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    t_saved = advance(f, [1e-4] * 1000)
    saved_out = f.get(OUTPUTS)
    state = f.slave.getFMUstate()
    steps = [1e-4, 3e-5, 2e-3, 1e-6] * 25
    first = traj_hex(f, steps, t_saved)
    f.slave.setFMUstate(state)
    assert f.get(OUTPUTS) == saved_out
    second = traj_hex(f, steps, t_saved)
    assert first == second
    assert first[0] != first[-1]  # it moved
    # the saved state is reusable and a stale time is refused after a restore
    f.slave.setFMUstate(state)
    with pytest.raises(Exception):
        f.slave.doStep(t_saved + sum(steps), 1e-4)
    assert_logged(f, "currentCommunicationPoint")
    assert traj_hex(f, steps[:8], t_saved) == first[:8]
    f.slave.freeFMUstate(state)


CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
from harness.system.fmu import load
args = json.loads(sys.stdin.read())
f = load(args["fmu"], "fresh_process")
state = f.slave.deSerializeFMUstate(bytes.fromhex(args["bytes"]))
f.slave.setFMUstate(state)
res = {"restored": [v.hex() for v in f.get(args["outputs"])], "traj": []}
t = args["t"]
for h in args["steps"]:
    f.slave.doStep(t, h)
    t += h
    res["traj"].append([v.hex() for v in f.get(args["outputs"])])
f.slave.freeFMUstate(state)
f.free()
sys.stdout.write(json.dumps(res))
"""


def serialized_state(f: FmuLike) -> bytes:
    state = f.slave.getFMUstate()
    try:
        return f.slave.serializeFMUstate(state)
    finally:
        f.slave.freeFMUstate(state)


def test_serialized_state_restores_bitwise_in_a_fresh_process(make_fmu: Callable[..., FmuLike],
                                                              plant_path: Path) -> None:
    f = make_fmu("plant")
    initialize(f, {"m_e": 2.5, "q0[1]": 0.7}, dv=STEP_V)
    t_saved = advance(f, [2e-4] * 500)
    blob = serialized_state(f)
    restored = [v.hex() for v in f.get(OUTPUTS)]
    steps = [1e-4, 7e-6, 1e-3, 2.5e-4] * 50
    here = traj_hex(f, steps, t_saved)
    payload = json.dumps({"fmu": str(plant_path), "bytes": blob.hex(), "t": t_saved, "steps": steps,
                          "outputs": OUTPUTS})
    res = subprocess.run([sys.executable, "-c", CHILD, str(ROOT)], input=payload, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    there = json.loads(res.stdout)
    assert there["restored"] == restored
    assert there["traj"] == here


def test_serialized_state_restores_in_process(make_fmu: Callable[..., FmuLike]) -> None:
    """Deserialised into another instance of this process (as a master's checkpoint would)."""
    a, b = make_fmu("plant", name="a"), make_fmu("plant", name="b")
    initialize(a, dv=STEP_V)
    t_saved = advance(a, [1e-3] * 50)
    blob = serialized_state(a)
    steps = [1e-4] * 100
    here = traj_hex(a, steps, t_saved)
    state = b.slave.deSerializeFMUstate(blob)
    b.slave.setFMUstate(state)
    assert traj_hex(b, steps, t_saved) == here
    b.slave.freeFMUstate(state)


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


def corruptions(blob: bytes) -> dict[str, bytes]:
    mid = len(blob) // 2
    return {
        "flipped_byte": blob[:mid] + bytes([blob[mid] ^ 0x01]) + blob[mid + 1:],
        "truncated": blob[:-8],
        "one_byte_short": blob[:-1],
        "one_byte_long": blob + b"\0",
        "single_byte": b"\0",
        "forged_nan_mass": forged(blob, PAPER_TRUE["m1"], math.nan),
        "forged_negative_inductance": forged(blob, 6.24e-3 * 1.5, -1.0),
    }


def test_corrupted_serialized_states_are_refused(make_fmu: Callable[..., FmuLike],
                                                 controller_path: Path) -> None:
    f = make_fmu("plant")
    initialize(f, {"L[2]": 6.24e-3 * 1.5}, dv=STEP_V)
    t_saved = advance(f, [1e-3] * 20)
    blob = serialized_state(f)
    good = f.slave.deSerializeFMUstate(blob)
    after = traj_hex(f, [1e-4] * 10, t_saved)
    ctrl = make_fmu("controller")
    bad_inputs = corruptions(blob) | {"controller_state": serialized_state_of_controller(ctrl)}
    for name, data in bad_inputs.items():
        n_err = len(f.messages(min_status=3))
        with pytest.raises(Exception):
            f.slave.deSerializeFMUstate(data, good)  # into the existing state: must not spoil it
        assert len(f.messages(min_status=3)) > n_err, f"{name}: refused without a message"
    assert any("checksum" in m for m in f.messages(min_status=3))
    assert_logged(f, "m1")
    assert_logged(f, "L[2]")
    # the instance and the earlier good state survived the refusals
    f.slave.setFMUstate(good)
    assert traj_hex(f, [1e-4] * 10, t_saved) == after
    f.slave.freeFMUstate(good)


def serialized_state_of_controller(ctrl: FmuLike) -> bytes:
    ctrl.slave.setupExperiment(startTime=0.0)
    ctrl.slave.enterInitializationMode()
    ctrl.slave.exitInitializationMode()
    return serialized_state(ctrl)


# ================================================================ (5) two instances


PARAMS_B = {"m_e": 1.0, "L[1]": 5.0e-3, "R[2]": 2.0, "K_PN[1]": 30.0, "q0[1]": 0.3, "q0[2]": 0.9, "h_max": 1e-5}


def lone_run(f: FmuLike, params: dict[str, float], dv: Sequence[float], steps: Sequence[float]) -> list[list[str]]:
    initialize(f, params, dv)
    return traj_hex(f, steps, 0.0)


def test_two_instances_interleaved_equal_each_alone(raw_factory: Callable[..., Raw]) -> None:
    steps = [1e-4, 2e-3, 3e-6, 5e-4] * 40
    a_alone = lone_run(raw_factory("a_alone"), {}, STEP_V, steps)
    b_alone = lone_run(raw_factory("b_alone"), PARAMS_B, (-4.0, 6.0), steps)
    assert a_alone != b_alone
    a, b = raw_factory("a"), raw_factory("b")
    assert a.slave.dll._handle == b.slave.dll._handle  # one library, two instances
    # initialise in an interleaved order too: B's parameters must not leak into A
    a.slave.setupExperiment(startTime=0.0)
    b.slave.setupExperiment(startTime=0.0)
    b.set(PARAMS_B)
    a.slave.enterInitializationMode()
    b.slave.enterInitializationMode()
    ua, ub = np.array(a.get(["u_hold[1]", "u_hold[2]"])), np.array(b.get(["u_hold[1]", "u_hold[2]"]))
    b.set({"u_P[1]": ub[0] - 4.0, "u_P[2]": ub[1] + 6.0})
    a.set({"u_P[1]": ua[0] + STEP_V[0], "u_P[2]": ua[1] + STEP_V[1]})
    b.slave.exitInitializationMode()
    a.slave.exitInitializationMode()
    a_traj, b_traj, t = [], [], 0.0
    for h in steps:
        b.slave.doStep(t, h)
        a.slave.doStep(t, h)
        t += h
        a_traj.append([v.hex() for v in a.get(OUTPUTS)])
        b_traj.append([v.hex() for v in b.get(OUTPUTS)])
    assert a_traj == a_alone
    assert b_traj == b_alone


def test_library_has_no_mutable_static_data(plant_path: Path, tmp_path: Path) -> None:
    """No writable global/static objects of ours (.data/.bss); only the C runtime's own."""
    so = shipped_library(plant_path, tmp_path)
    table = subprocess.run(["objdump", "-t", str(so)], capture_output=True, text=True, check=True).stdout
    crt = {"completed.0", "__dso_handle", "__TMC_END__"}
    mutable = []
    for line in table.splitlines():
        parts = line.split()
        if len(parts) >= 5 and " O " in line and parts[-3] in (".data", ".bss") and parts[-1] not in crt:
            mutable.append(parts[-1])
    assert mutable == [], f"mutable static objects: {mutable}"


# ================================================================ (6) bad input, call sequence


@pytest.mark.parametrize("name,value", [
    ("m1", 0.0), ("m1", -1.0), ("m2", 0.0), ("m_e", -0.5), ("L[1]", 0.0), ("L[2]", -1e-3),
    ("l1", 0.0), ("l2", -1.0), ("R[1]", 0.0), ("K_PN[2]", 0.0),
    ("l1", math.nan), ("J[2]", math.nan), ("q0[1]", math.nan), ("K_e[1]", math.inf), ("h_max", 0.0),
])
def test_invalid_parameter_refused_with_its_name(make_fmu: Callable[..., FmuLike], plant_md, name: str,  # noqa: ANN001
                                                 value: float) -> None:
    f = make_fmu("plant")
    with pytest.raises(Exception):
        f.set({name: value})
    assert_logged(f, name)
    # nothing was changed: the FMU still initialises with the start value
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    start = {v.name: float(v.start) for v in plant_md.modelVariables if v.start is not None}
    assert f.get([name]) == [start[name]]
    f.slave.exitInitializationMode()
    f.slave.doStep(0.0, 1e-3)


def test_refused_set_changes_nothing(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    with pytest.raises(Exception):
        f.set({"m1": 20.0, "m2": -1.0})
    assert_logged(f, "m2")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    assert f.get(["m1", "m2"]) == [PAPER_TRUE["m1"], PAPER_TRUE["m2"]]


@pytest.mark.parametrize("name,value", [("u_P[1]", math.inf), ("u_P[2]", math.nan), ("tau_dist[1]", -math.inf),
                                        ("tau_dist[2]", math.nan)])
def test_non_finite_input_refused(make_fmu: Callable[..., FmuLike], name: str, value: float) -> None:
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    f.slave.doStep(0.0, 1e-3)
    before = f.get(OUTPUTS + [name])
    with pytest.raises(Exception):
        f.set({name: value})
    assert_logged(f, name, "not finite")
    assert f.get(OUTPUTS + [name]) == before
    f.slave.doStep(1e-3, 1e-3)  # still usable
    assert np.isfinite(f.get(OUTPUTS)).all()


@pytest.mark.parametrize("volts,h,words", [
    (1e30, 1e-5, ("diverges", "I_P")),     # huge but finite after the step: the runaway check
    (1e30, 1e-2, ("non-finite",)),         # overflows to inf/NaN within the step
    (-1e300, 1e-4, ("non-finite",)),
])
def test_diverging_state_refused_not_garbage(make_fmu: Callable[..., FmuLike], volts: float, h: float,
                                            words: tuple[str, ...]) -> None:
    f = make_fmu("plant")
    initialize(f)
    f.slave.doStep(0.0, 1e-3)
    last_good = f.get(OUTPUTS)
    f.set({"u_P[1]": volts})
    with pytest.raises(Exception):
        f.slave.doStep(1e-3, h)
    assert_logged(f, "fmi2DoStep", *words)
    after = f.get(OUTPUTS)
    assert np.isfinite(after).all()
    assert after == last_good, "a refused step must leave the last good state"
    with pytest.raises(Exception):
        f.slave.doStep(1e-3 + h, 1e-3)  # error state: no further steps
    f.slave.reset()  # but it can be reset and used again
    initialize(f)
    f.slave.doStep(0.0, 1e-3)


def test_outputs_after_a_failed_step_are_the_last_good_state(make_fmu: Callable[..., FmuLike]) -> None:
    """After fmi2Error the master may still read outputs for diagnosis: they must be the state at
    the last successful communication point, even when it did not read them before."""
    f = make_fmu("plant")
    initialize(f, dv=STEP_V)
    t = advance(f, [1e-3] * 100)
    ref = make_fmu("plant")
    initialize(ref, dv=STEP_V)
    run_segments(ref, [[1e-3] * 100])
    f.set({"u_P[1]": 1e30})
    with pytest.raises(Exception):
        f.slave.doStep(t, 1e-5)
    assert f.get(STATE) == ref.get(STATE)


@pytest.mark.parametrize("h_max,h", [(1e-9, 1.00001e-2), (2e-5, 201.0)])
def test_step_needing_too_many_substeps_refused(make_fmu: Callable[..., FmuLike], h_max: float, h: float) -> None:
    f = make_fmu("plant")
    initialize(f, {"h_max": h_max})
    t0 = time.perf_counter()
    with pytest.raises(Exception):
        f.slave.doStep(0.0, h)
    assert time.perf_counter() - t0 < 0.5, "refused only after doing the work"
    assert_logged(f, "sub-steps", "h_max")


def test_tiny_h_max_works_for_short_steps(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    initialize(f, {"h_max": 1e-9}, dv=STEP_V)
    f.slave.doStep(0.0, 1e-5)  # 1e4 sub-steps
    g = make_fmu("plant")
    initialize(g, dv=STEP_V)
    g.slave.doStep(0.0, 1e-5)
    # 1e4 sub-steps against one: equal up to rounding
    np.testing.assert_allclose(state_of(f), state_of(g), rtol=1e-9, atol=1e-15)
    assert state_of(f)[4] != state_of(f)[5]


def test_wrong_guid_fails_to_instantiate(raw_factory: Callable[..., Raw]) -> None:
    raw = raw_factory("wrong_guid", guid="{00000000-0000-0000-0000-000000000000}", instantiate=False)
    with pytest.raises(Exception):
        raw.slave.instantiate(callbacks=raw.callbacks)
    assert raw.slave.component is None
    assert any("GUID" in m for m in raw.messages(min_status=3)), raw.log


def test_model_exchange_refused(raw_factory: Callable[..., Raw], plant_md) -> None:  # noqa: ANN001
    raw = raw_factory("me", instantiate=False)
    resource = (Path(raw.slave.unzipDirectory) / "resources").as_uri()
    comp = raw.slave.fmi2Instantiate(b"me", fmi2ModelExchange, plant_md.guid.encode(), resource.encode(),
                                     ctypes.byref(raw.callbacks), 0, 0)
    assert comp is None
    assert any("co-simulation" in m for m in raw.messages(min_status=3)), raw.log
    # and the same call as co-simulation works (the refusal was about the type)
    comp = raw.slave.fmi2Instantiate(b"cs", fmi2CoSimulation, plant_md.guid.encode(), resource.encode(),
                                     ctypes.byref(raw.callbacks), 0, 0)
    assert comp is not None
    raw.slave.fmi2FreeInstance(comp)


def test_illegal_call_sequence_returns_error(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    s = f.slave
    for call in (lambda: s.doStep(0.0, 1e-3), lambda: s.exitInitializationMode(), lambda: s.terminate(),
                 lambda: f.get(["q[1]"])):
        with pytest.raises(Exception):
            call()
    assert_logged(f, "fmi2DoStep", "illegal call sequence")
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    for call in (lambda: s.doStep(0.0, 1e-3), lambda: s.enterInitializationMode(),
                 lambda: s.setupExperiment(startTime=0.0)):
        with pytest.raises(Exception):
            call()
    q_init = f.get(["q[1]", "u_hold[1]"])
    for name in ("q[1]", "u_hold[1]", "I_P[2]"):
        with pytest.raises(Exception):
            f.set({name: 1.0})
        assert_logged(f, name, "cannot be set")
    assert f.get(["q[1]", "u_hold[1]"]) == q_init
    f.set({"u_P[1]": q_init[1], "u_P[2]": f.get(["u_hold[2]"])[0]})
    s.exitInitializationMode()
    with pytest.raises(Exception):
        f.set({"m1": 20.0})
    assert_logged(f, "m1", "fixed parameter")
    assert f.get(["m1"]) == [PAPER_TRUE["m1"]]
    with pytest.raises(Exception):
        f.set({"q[2]": 0.0})
    # none of that disturbed the instance: it steps like a fresh one
    s.doStep(0.0, 1e-3)
    g = make_fmu("plant")
    initialize(g)
    g.slave.doStep(0.0, 1e-3)
    assert f.get(OUTPUTS) == g.get(OUTPUTS)
    s.terminate()
    with pytest.raises(Exception):
        s.doStep(1e-3, 1e-3)
    with pytest.raises(Exception):
        f.set({"u_P[1]": 1.0})


def test_null_instance_returns_error(make_fmu: Callable[..., FmuLike]) -> None:
    s = make_fmu("plant").slave
    for call in (lambda: s.fmi2DoStep(None, 0.0, 1e-3, 1), lambda: s.fmi2EnterInitializationMode(None),
                 lambda: s.fmi2Reset(None)):
        with pytest.raises(Exception):
            call()


def test_invalid_step_size_refused(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    initialize(f)
    for h in (0.0, -1e-3, math.nan, math.inf):
        with pytest.raises(Exception):
            f.slave.doStep(0.0, h)
    assert_logged(f, "communicationStepSize")
    f.slave.doStep(0.0, 1e-3)


def test_communication_point_checked_with_relative_tolerance(make_fmu: Callable[..., FmuLike]) -> None:
    f, g = make_fmu("plant"), make_fmu("plant")
    initialize(f, dv=STEP_V)
    initialize(g, dv=STEP_V)
    t = 0.0
    for _ in range(500):
        f.slave.doStep(t, 1e-3)
        g.slave.doStep(t, 1e-3)
        t += 1e-3
    for wrong in (t * (1 + 1e-8), t - 1e-3, t + 1e-3, math.nan):
        with pytest.raises(Exception):
            f.slave.doStep(wrong, 1e-3)
    assert_logged(f, "currentCommunicationPoint")
    f.slave.doStep(t * (1 + 1e-10), 1e-3)  # e.g. a master counting integer nanoseconds
    g.slave.doStep(t, 1e-3)
    assert f.get(OUTPUTS) == g.get(OUTPUTS)
    nanoseconds = round((t + 1e-3) * 1e9)
    f.slave.doStep(nanoseconds * 1e-9, 1e-3)


def test_outputs_readable_in_initialization_mode(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant")
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    arm = TextbookArm(PAPER_TRUE)
    r = np.array([PAPER_TRUE["R[1]"], PAPER_TRUE["R[2]"]])

    def expect(q0: np.ndarray) -> list[float]:
        i0 = arm.holding_current(q0)
        return [*q0, 0.0, 0.0, *i0, *(r * i0)]

    np.testing.assert_allclose(f.get(OUTPUTS), expect(Q0_PAPER), rtol=1e-12, atol=0.0)
    # outputs follow a parameter changed in initialisation mode (initial unknowns depend on it)
    q0 = np.array([0.2, 1.3])
    f.set({"q0[1]": q0[0], "q0[2]": q0[1]})
    np.testing.assert_allclose(f.get(OUTPUTS), expect(q0), rtol=1e-12, atol=0.0)
    f.slave.exitInitializationMode()
    np.testing.assert_allclose(f.get(OUTPUTS), expect(q0), rtol=1e-12, atol=0.0)


def init_outputs_and_run(f: FmuLike, steps: Sequence[float]) -> tuple[list[float], list[list[str]]]:
    """From instantiated (or reset) with start values: outputs in initialisation mode, then a run."""
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    init_out = f.get(OUTPUTS)
    f.set({"u_P[1]": init_out[6] + STEP_V[0], "u_P[2]": init_out[7] + STEP_V[1]})
    f.slave.exitInitializationMode()
    return init_out, traj_hex(f, steps, 0.0)


def test_reset_returns_to_start_values(make_fmu: Callable[..., FmuLike], plant_md) -> None:  # noqa: ANN001
    settable = [v.name for v in plant_md.modelVariables if v.causality in ("parameter", "input")]
    start = {v.name: float(v.start) for v in plant_md.modelVariables if v.name in settable}
    steps = [1e-3] * 50
    fresh_init, fresh_traj = init_outputs_and_run(make_fmu("plant"), steps)
    f = make_fmu("plant")
    initialize(f, PARAMS_B, dv=(-4.0, 6.0))
    traj_hex(f, [1e-3] * 100, 0.0)
    f.set({"tau_dist[1]": 3.0})
    f.slave.reset()
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    assert dict(zip(settable, f.get(settable))) == start
    f.slave.reset()  # reset from initialisation mode too
    init_out, traj = init_outputs_and_run(f, steps)
    assert init_out == fresh_init
    assert traj == fresh_traj  # time restarts at 0, the state is the initial one


def test_log_categories_and_call_trace(make_fmu: Callable[..., FmuLike]) -> None:
    f = make_fmu("plant", logging_on=True)
    # loggingOn turns on every category except the call trace, which is asked for by name
    f.slave.setupExperiment(startTime=0.0)
    assert not any(r.category == "logCalls" for r in f.log)
    f.slave.reset()
    f.slave.setDebugLogging(True, ["logCalls"])
    initialize(f)
    f.slave.doStep(0.0, 1e-3)
    calls = [r.message for r in f.log if r.category == "logCalls"]
    for fn in ("fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2DoStep"):
        assert any(fn in m for m in calls), f"{fn} not traced: {calls}"
    f.slave.setDebugLogging(False, ["logCalls"])
    n = len(f.log)
    f.slave.doStep(1e-3, 1e-3)
    assert not any(r.category == "logCalls" for r in f.log[n:])
    with pytest.raises(Exception):
        f.slave.setDebugLogging(True, ["noSuchCategory"])
    assert_logged(f, "noSuchCategory")


# ================================================================ (7) the shared library


def shipped_library(plant_path: Path, dest: Path) -> Path:
    with zipfile.ZipFile(plant_path) as z:
        z.extract("binaries/linux64/rled_plant.so", dest)
    return dest / "binaries" / "linux64" / "rled_plant.so"


def test_library_depends_on_libc_and_libm_only(plant_path: Path, tmp_path: Path) -> None:
    so = shipped_library(plant_path, tmp_path)
    out = subprocess.run(["ldd", str(so)], capture_output=True, text=True, check=True).stdout
    libs = {line.split()[0] for line in out.splitlines() if line.strip()}
    assert libs, out
    allowed = ("linux-vdso.so", "libc.so", "libm.so", "ld-linux")
    extra = [lib for lib in libs if not any(Path(lib).name.startswith(a) for a in allowed)]
    assert extra == [], out
    assert any(lib.startswith("libm.so") for lib in libs)  # ldd did list real dependencies


def test_library_exports_only_fmi2_symbols(plant_path: Path, tmp_path: Path) -> None:
    so = shipped_library(plant_path, tmp_path)
    out = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True,
                         check=True).stdout
    names = [line.split()[-1] for line in out.splitlines() if line.strip()]
    assert [n for n in names if not n.startswith("fmi2")] == [], out
    required = {"fmi2Instantiate", "fmi2DoStep", "fmi2GetReal", "fmi2SetReal", "fmi2GetFMUstate",
                "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate", "fmi2Reset", "fmi2FreeInstance"}
    assert required <= set(names)
