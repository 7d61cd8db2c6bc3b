"""The drive and the sensors as parameters of the FMUs (ideal by default): the plant's voltage
limit, encoder and current noise, the controller's computation delay, output limit with
anti-windup and its own step limit h_lim_hat, in FMI 2.0 and 3.0.

Expected values are hand computations written out below (the count an angle rounds to, the
clamp, the shifted sequence of a one-sample delay, h_lim_hat from gains (29) of
harness/paper/oya_reference.py), never the FMU's own output.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from fmu_src.tools.mdgen import controller_h_lim, load_spec, starts  # noqa: E402
from harness.paper.oya_reference import gains_29  # noqa: E402
from harness.system.fmu import Fmu, load, model_description  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DIST = ROOT / "dist"
PLANTS = {2: DIST / "rled_plant.fmu", 3: DIST / "rled_plant_fmi3.fmu"}
CONTROLLERS = {2: DIST / "oya_controller.fmu", 3: DIST / "oya_controller_fmi3.fmu"}
DEG = math.pi / 180.0


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def fmi(request: pytest.FixtureRequest) -> int:
    return request.param


@pytest.fixture
def made() -> Iterator[list[Fmu]]:
    fmus: list[Fmu] = []
    yield fmus
    for f in fmus:
        f.free()


def instance(kind: str, fmi: int, made: list[Fmu], params: dict[str, float] | None = None,
             inputs: dict[str, float] | None = None) -> Fmu:
    """An instance of the plant or controller in step mode at t = 0, after params and inputs."""
    path = (PLANTS if kind == "plant" else CONTROLLERS)[fmi]
    if not path.is_file():
        pytest.fail(f"{path} is missing: run ./build.sh first")
    f = load(path, f"{kind}{len(made)}")
    made.append(f)
    f.setup_experiment(0.0)
    f.set(params or {})
    f.enter_initialization_mode()
    f.set(inputs or {})
    f.exit_initialization_mode()
    return f


# ---------------------------------------------------------------- the plant's drive and sensors


def test_encoder_rounds_to_the_nearest_count(fmi: int, made: list[Fmu]) -> None:
    # 16 bits: dq = 2 pi / 65536. 65 deg is 65/360 * 65536 = 11832.89 counts -> 11833;
    # -40 deg is -7281.78 counts -> -7282.
    f = instance("plant", fmi, made, {"encoder_bits": 16, "q0[1]": 65 * DEG, "q0[2]": -40 * DEG})
    dq = 2 * math.pi / 65536
    assert f.get(["q_m[1]", "q_m[2]"]) == [11833 * dq, -7282 * dq]
    assert f.get(["q[1]", "q[2]"]) == [65 * DEG, -40 * DEG]   # the true angle is untouched
    # half a count rounds up (floor(x + 1/2)), on either side of zero; 3 bits: dq = pi / 4
    g = instance("plant", fmi, made, {"encoder_bits": 3, "q0[1]": 2.5 * math.pi / 4, "q0[2]": -2.5 * math.pi / 4})
    assert g.get(["q_m[1]", "q_m[2]"]) == [3 * math.pi / 4, -2 * math.pi / 4]


def test_encoder_and_noise_off_are_the_true_values(fmi: int, made: list[Fmu]) -> None:
    f = instance("plant", fmi, made, {"q0[1]": 0.123456789})
    f.set({"u_P[1]": 5.0, "u_P[2]": -3.0})
    for k in range(3):
        assert f.get(["q_m[1]", "q_m[2]", "I_m[1]", "I_m[2]"]) == f.get(["q[1]", "q[2]", "I_P[1]", "I_P[2]"])
        f.do_step(k * 1e-3, 1e-3)


def test_voltage_limit_clamps_what_the_armature_sees(fmi: int, made: list[Fmu]) -> None:
    limited = instance("plant", fmi, made, {"u_max": 48.0})
    ideal = instance("plant", fmi, made)
    for u, seen in ((100.0, 48.0), (-100.0, -48.0), (10.0, 10.0), (48.0, 48.0)):
        limited.set({"u_P[1]": u, "u_P[2]": -u})
        assert limited.get(["u_applied[1]", "u_applied[2]", "u_P[1]"]) == [seen, -seen, u]
    ideal.set({"u_P[1]": 1e4})
    assert ideal.get(["u_applied[1]"]) == [1e4]   # u_max = 0: no limit
    # the arm moves as under the clamped voltage: bitwise the ideal plant driven with 48 V
    limited.set({"u_P[1]": 100.0, "u_P[2]": -100.0})
    ideal.set({"u_P[1]": 48.0, "u_P[2]": -48.0})
    state = ["q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]"]
    t = 0.0
    for _ in range(5):
        limited.do_step(t, 1e-3)
        ideal.do_step(t, 1e-3)
        t += 1e-3
    assert limited.get(state) == ideal.get(state)
    assert ideal.get(["I_P[1]"]) != instance("plant", fmi, made).get(["I_P[1]"])  # the voltage did act


def noisy_run(fmi: int, made: list[Fmu], seed: int, n: int, sigma: float = 0.01, h: float = 1e-5,
              params: dict[str, float] | None = None) -> np.ndarray:
    """I_m - I_P at n communication points (the arm at rest under u_hold)."""
    f = instance("plant", fmi, made, {"current_noise": sigma, "noise_seed": seed, **(params or {})})
    u_hold = f.get(["u_hold[1]", "u_hold[2]"])
    f.set({"u_P[1]": u_hold[0], "u_P[2]": u_hold[1]})
    vrs = f.vrs(["I_m[1]", "I_m[2]", "I_P[1]", "I_P[2]"])
    out = np.empty((n, 2))
    t = 0.0
    for k in range(n):
        v = f.get_real(vrs)
        out[k] = [v[0] - v[2], v[1] - v[3]]
        f.do_step(t, h)
        t += h
    return out


def test_current_noise_statistics(made: list[Fmu]) -> None:
    sigma = 0.01
    e = noisy_run(2, made, seed=1, n=100_000, sigma=sigma)
    for ch in range(2):
        assert abs(e[:, ch].mean()) < 0.01 * sigma, ch
        assert abs(e[:, ch].std() - sigma) < 0.01 * sigma, ch
    # the two channels and successive points are independent draws
    assert abs(np.corrcoef(e[:, 0], e[:, 1])[0, 1]) < 0.02
    assert abs(np.corrcoef(e[1:, 0], e[:-1, 0])[0, 1]) < 0.02


def test_noise_is_a_function_of_seed_channel_and_point(fmi: int, made: list[Fmu]) -> None:
    a, b, c = (noisy_run(fmi, made, seed=s, n=200) for s in (7, 7, 8))
    assert a.tobytes() == b.tobytes()
    assert not np.any(a == c)
    # noise_seed counts: a fractional seed is refused when initialisation ends
    f = load(PLANTS[fmi], "frac")
    made.append(f)
    f.setup_experiment(0.0)
    f.set({"noise_seed": 1.5})
    f.enter_initialization_mode()
    with pytest.raises(FMICallException):
        f.exit_initialization_mode()
    assert any("noise_seed" in m and "integer" in m for m in f.messages(3))


def test_fmu_state_reproduces_the_noise(fmi: int, made: list[Fmu]) -> None:
    f = instance("plant", fmi, made, {"current_noise": 0.05, "noise_seed": 3, "encoder_bits": 12})
    names = ["q_m[1]", "q_m[2]", "I_m[1]", "I_m[2]", "q[1]", "I_P[1]"]
    f.set({"u_P[1]": 5.0, "u_P[2]": -3.0})
    t, h = 0.0, 1e-3
    for _ in range(10):
        f.do_step(t, h)
        t += h
    state = f.get_fmu_state()
    first = []
    for k in range(10):
        f.do_step(t + k * h, h)
        first.append(f.get(names))
    f.set_fmu_state(state)
    again = []
    for k in range(10):
        f.do_step(t + k * h, h)
        again.append(f.get(names))
    f.free_fmu_state(state)
    assert np.array(first).tobytes() == np.array(again).tobytes()


# ---------------------------------------------------------------- the controller on a drive

REST = {"q[1]": 65 * DEG, "q[2]": -40 * DEG, "q_d[1]": 60 * DEG, "q_d[2]": -45 * DEG, "I_P[1]": 3.0, "I_P[2]": -1.0}
MOVE = {"q[1]": 64 * DEG, "q[2]": -41 * DEG, "q_d[1]": 61 * DEG, "q_d[2]": -44 * DEG, "I_P[1]": 2.5, "I_P[2]": -1.5}


def controller_outputs(f: Fmu, steps: list[dict[str, float]], h: float) -> list[list[float]]:
    """u_P at each communication point, the inputs of step k set at t_k."""
    out, t = [], 0.0
    for inputs in steps:
        f.set(inputs)
        out.append(f.get(["u_P[1]", "u_P[2]", "int_s_hat[1]", "int_s_hat[2]"]))
        f.do_step(t, h)
        t += h
    return out


def test_one_sample_delay_shifts_the_output(fmi: int, made: list[Fmu]) -> None:
    u_bar = {"u_bar[1]": 7.0, "u_bar[2]": -2.0}
    seq = [MOVE, REST, MOVE, MOVE, REST]
    h = 2e-6
    now = controller_outputs(instance("controller", fmi, made, u_bar, REST), seq, h)
    late = controller_outputs(instance("controller", fmi, made, {**u_bar, "delay_samples": 1}, REST), seq, h)
    # the output from t_k on is the one computed from the inputs at t_(k-1); u_bar at t_0
    assert [r[:2] for r in late] == [[7.0, -2.0]] + [r[:2] for r in now[:-1]]
    assert [r[2:] for r in late] == [r[2:] for r in now]   # the observer is not delayed


def test_output_limit_and_anti_windup(fmi: int, made: list[Fmu]) -> None:
    h = 2e-6
    seq = [REST] * 4
    free = controller_outputs(instance("controller", fmi, made, {}, REST), seq, h)
    # q_tilde = +5 deg on both joints: s_hat > 0, its integral grows, and u of (30) =
    # -beta gamma_s Gamma_I (s_hat + int s_hat) + ... is negative and falls further
    u0 = free[0][:2]
    assert u0[0] < 0 and u0[1] < 0
    assert all(free[k][2 + i] > free[k - 1][2 + i] for k in range(1, len(seq)) for i in range(2))
    u_max = 0.5 * min(abs(u0[0]), abs(u0[1]))
    # saturated low and integrating would push it lower: the integral stays at 0
    low = controller_outputs(instance("controller", fmi, made, {"u_max": u_max}, REST), seq, h)
    assert [r[:2] for r in low] == [[-u_max, -u_max]] * len(seq)
    assert [r[2:] for r in low] == [[0.0, 0.0]] * len(seq)
    # u_bar = -2 u0 mirrors the command to +|u0|: saturated high, and the same integral now pulls
    # it back inside: it integrates as without a limit
    u_bar = {"u_bar[1]": -2 * u0[0], "u_bar[2]": -2 * u0[1]}
    high = controller_outputs(instance("controller", fmi, made, {"u_max": u_max, **u_bar}, REST), seq, h)
    assert [r[:2] for r in high] == [[u_max, u_max]] * len(seq)
    assert [r[2:] for r in high] == [r[2:] for r in free]


def hand_h_lim(beta: float, delay: int, L: float = 0.0052, R: float = 2.0) -> float:
    """h_lim_hat of Section IV's gains: the sampled current loop with the nominal motor."""
    gs = [63.0, 15.0, 85.0, 210.0]
    ge = [3.4, 0.11, 12.0, 3.1, 150.0]
    gI = [1.7, 1.3e-3, 7.6e-3, 2.5e-2, 0.39]
    _, _, gamma_I = gains_29(beta, 1.3, gs, ge, gI, L)
    h = (L / R) * math.log((gamma_I + R) / (gamma_I - R))
    return h / 2 if delay else h


@pytest.mark.parametrize("beta,delay", [(2.0, 0), (2.0, 1), (10.0, 0)])
def test_h_lim_hat(fmi: int, made: list[Fmu], beta: float, delay: int) -> None:
    f = instance("controller", fmi, made, {"beta": beta, "delay_samples": delay}, REST)
    [h_lim] = f.get(["h_lim_hat"])
    assert h_lim == pytest.approx(hand_h_lim(beta, delay), rel=1e-12)
    assert h_lim == pytest.approx({2.0: 8.1708e-6, 10.0: 6.4598e-7}[beta] / (2 if delay else 1), rel=1e-3)


def test_default_step_is_half_h_lim_hat(fmi: int, made: list[Fmu]) -> None:
    md = model_description(CONTROLLERS[fmi])
    [h_lim] = instance("controller", fmi, made, {}, REST).get(["h_lim_hat"])
    assert float(md.defaultExperiment.stepSize) == pytest.approx(0.5 * h_lim, rel=1e-14)
    assert controller_h_lim(starts(load_spec(ROOT / "modelDescription" / "controller.toml", fmi))) == \
        pytest.approx(h_lim, rel=1e-14)


def test_no_limit_when_gamma_I_is_below_R_hat(fmi: int, made: list[Fmu]) -> None:
    f = instance("controller", fmi, made, {"R_hat[1]": 1e5, "R_hat[2]": 1e5}, REST)
    [h_lim] = f.get(["h_lim_hat"])
    assert h_lim == np.finfo(float).max
    f.do_step(0.0, 1e-2)
    assert not f.messages(1)


def test_warns_once_at_the_first_step_above_h_lim_hat(fmi: int, made: list[Fmu]) -> None:
    f = instance("controller", fmi, made, {}, REST)
    [h_lim] = f.get(["h_lim_hat"])
    f.do_step(0.0, 0.5 * h_lim)
    assert not f.messages(1)
    t = 0.5 * h_lim
    for _ in range(3):
        f.do_step(t, 1e-3)
        t += 1e-3
    warnings = [r.message for r in f.log if r.status == 1]
    assert len(warnings) == 1, warnings
    assert f"{h_lim:g}" in warnings[0] and "0.001" in warnings[0] and "harness design" in warnings[0]


def test_strict_step_refuses_the_step(fmi: int, made: list[Fmu]) -> None:
    f = instance("controller", fmi, made, {"strict_step": 1}, REST)
    [h_lim] = f.get(["h_lim_hat"])
    with pytest.raises(FMICallException) as exc:
        f.do_step(0.0, 1e-3)
    assert exc.value.status == 3
    assert any("strict_step" in m and f"{h_lim:g}" in m for m in f.messages(3))
    f.do_step(0.0, 0.5 * h_lim)   # refused before any work: a shorter step is taken
    assert f.get(["u_P[1]"])[0] == f.get(["u_P[1]"])[0]
    with pytest.raises(FMICallException):
        instance("controller", fmi, made, {"strict_step": 0.5}, REST)


# ---------------------------------------------------------------- in another tool: a plain fmpy loop


def plain_fmpy_pair(fmi: int, tmp: Path, strict: bool) -> tuple[list[str], list[bool]]:
    """Both FMUs with fmpy's own FMU2Slave / FMU3Slave and a logger of our own (no harness code),
    coupled by hand at h = 1e-3 s for two steps (the loop diverges at this step: the plant refuses a
    third); the controller's log lines (status >= Warning) and whether each controller step succeeded."""
    from fmpy import extract, read_model_description
    from fmpy.fmi1 import FMICallException as CallError
    logged: list[str] = []
    slaves = {}
    for kind, path in (("plant", PLANTS[fmi]), ("controller", CONTROLLERS[fmi])):
        md = read_model_description(str(path))
        unzip = extract(str(path), unzipdir=str(tmp / kind))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        if fmi == 2:
            from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, defaultCallbacks
            s = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=kind)

            def log2(env, name, status, category, message, kind=kind):  # noqa: ANN001
                if status >= 1 and kind == "controller":
                    logged.append(message.decode())
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(log2)
            cb.allocateMemory, cb.freeMemory = defaultCallbacks.allocateMemory, defaultCallbacks.freeMemory
            s.instantiate(callbacks=cb)
            s._keep = cb
            s.setupExperiment(startTime=0.0)
        else:
            from fmpy.fmi3 import FMU3Slave, fmi3LogMessageCallback
            s = FMU3Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=kind)

            def log3(env, status, category, message, kind=kind):  # noqa: ANN001
                if status >= 1 and kind == "controller":
                    logged.append(message.decode())
            s.instantiate(logMessage=log3)
        slaves[kind] = (s, vr)
    (P, pv), (C, cv) = slaves["plant"], slaves["controller"]
    get = (lambda s, v, names: s.getReal([v[n] for n in names])) if fmi == 2 else \
        (lambda s, v, names: s.getFloat64([v[n] for n in names]))
    put = (lambda s, v, d: s.setReal([v[n] for n in d], list(d.values()))) if fmi == 2 else \
        (lambda s, v, d: s.setFloat64([v[n] for n in d], list(d.values())))
    P.enterInitializationMode()
    u_hold = get(P, pv, ["u_hold[1]", "u_hold[2]"])
    P.exitInitializationMode()
    put(C, cv, {"u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1], "strict_step": 1.0 if strict else 0.0})
    C.enterInitializationMode()
    ins = ["q[1]", "q[2]", "I_P[1]", "I_P[2]"]
    y0 = get(P, pv, ins)
    put(C, cv, {**dict(zip(ins, y0)), "q_d[1]": y0[0], "q_d[2]": y0[1]})   # hold the arm where it rests
    C.exitInitializationMode()
    ok = []
    h = 1e-3
    for k in range(2):
        put(C, cv, dict(zip(ins, get(P, pv, ins))))
        put(P, pv, dict(zip(["u_P[1]", "u_P[2]"], get(C, cv, ["u_P[1]", "u_P[2]"]))))
        try:
            C.doStep(k * h, h)
            ok.append(True)
        except CallError:
            ok.append(False)
            break
        P.doStep(k * h, h)
    for s in (C, P):
        s.terminate() if ok and ok[-1] else None
        s.freeInstance()
    return logged, ok


def test_a_plain_fmpy_loop_gets_the_warning_at_the_first_step(fmi: int, tmp_path: Path) -> None:
    logged, ok = plain_fmpy_pair(fmi, tmp_path, strict=False)
    assert ok == [True, True]
    assert len(logged) == 1, logged   # once, at the first step
    assert "h = 0.001 s exceeds h_lim_hat = 8.17082e-06 s" in logged[0] and "harness design" in logged[0]


def test_a_plain_fmpy_loop_with_strict_step_gets_an_error(fmi: int, tmp_path: Path) -> None:
    logged, ok = plain_fmpy_pair(fmi, tmp_path, strict=True)
    assert ok == [False]
    assert any("strict_step = 1" in m and "refused" in m for m in logged)


def test_controller_state_keeps_the_delay_and_the_warning(fmi: int, made: list[Fmu]) -> None:
    f = instance("controller", fmi, made, {"delay_samples": 1, "u_max": 1e5}, REST)
    h = 5e-5   # above h_lim_hat: the warning is part of what the state restores
    seq = [MOVE, REST] * 4
    controller_outputs(f, seq[:3], h)
    state = f.get_fmu_state()
    n_warn = len(f.messages(1))
    first = [r for r in controller_outputs_from(f, seq[3:], h, 3 * h)]
    f.set_fmu_state(state)
    again = [r for r in controller_outputs_from(f, seq[3:], h, 3 * h)]
    f.free_fmu_state(state)
    assert np.array(first).tobytes() == np.array(again).tobytes()
    assert n_warn == 1 and len(f.messages(1)) == 1   # warned at the first step, not again after the restore


def controller_outputs_from(f: Fmu, steps: list[dict[str, float]], h: float, t: float) -> list[list[float]]:
    out = []
    for inputs in steps:
        f.set(inputs)
        out.append(f.get(["u_P[1]", "u_P[2]", "int_s_hat[1]", "int_s_hat[2]", "s_hat[1]"]))
        f.do_step(t, h)
        t += h
    return out
