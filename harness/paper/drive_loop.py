"""The reference of a run on a drive: the same sampled loop, in Python, without the FMUs' C.

What the monolithic solution (harness/paper/monolithic.py) is to an ideal run, this is to a run
on a drive (docs/drive.md): the symbolic plant (fmu_src/model/rled.py through CasADi, RK4 with the
applied voltage held over each sample, the FMU's number of sub-steps) and the separate Python
transcription of the controller (harness/paper/oya_reference.py, the observer in its original
coordinates, advanced exactly over each sample with q_tilde held), closed through the drive: the
encoder's rounding, the current sensor's noise (the same counter-based draws as the plant FMU's),
the computation delay, the controller's own output limit with its anti-windup, the amplifier's
clamp. The sample period is the drive's: a sampled loop is what the explicit coupling computes
exactly, so the two agree to round-off until the loop's own sensitivity amplifies it.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from fmu_src.model import rled as model
from harness.paper.oya_reference import OyaReference

MASK64 = (1 << 64) - 1
RK4_STEP_PER_TAU = 0.1   # the plant FMU's sub-step rule (plant_model.c)
MASS_SWEEP = 720


def mix64(z: int) -> int:
    """splitmix64's finaliser (the plant FMU's mix64)."""
    z = (z + 0x9E3779B97F4A7C15) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def gauss_at(seed: int, channel: int, k: int) -> float:
    """The plant FMU's noise draw: a pure function of (seed, channel, k), Box-Muller."""
    key = mix64(mix64(mix64(seed) ^ channel) ^ k)
    u1 = ((mix64(key ^ 1) >> 11) + 1) * 2.0 ** -53
    u2 = (mix64(key ^ 2) >> 11) * 2.0 ** -53
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


def encoder(q: np.ndarray, bits: int) -> np.ndarray:
    if not bits:
        return q
    dq = math.ldexp(2.0 * math.pi, -bits)
    return dq * np.floor(q / dq + 0.5)


def substeps(plant: dict[str, float], p: list[float], h: float) -> int:
    """The plant FMU's RK4 sub-steps per communication step (plant_model.c substep_bound)."""
    mass = model.numeric_functions()["rled_mass"]
    lo = math.inf
    for k in range(MASS_SWEEP):
        M = np.array(mass([0.0, 2.0 * math.pi * k / MASS_SWEEP], p)).reshape(2, 2)
        lo = min(lo, float(np.linalg.eigvalsh(M)[0]))
    rate = max(max(plant[f"R[{i}]"] / plant[f"L[{i}]"],
                   math.sqrt(plant[f"K_e[{i}]"] * plant[f"K_PN[{i}]"] / (plant[f"L[{i}]"] * lo))) for i in (1, 2))
    h_sub = min(plant["h_max"], RK4_STEP_PER_TAU / rate)
    return max(1, math.ceil(h / h_sub))


def advance(ctrl: OyaReference, state: np.ndarray, qt: np.ndarray, h: float) -> np.ndarray:
    """(15) and Z' = s_hat over h with q_tilde held, in closed form: s_e' = -gamma_e (s_e + c q_tilde)."""
    ge, c = ctrl.gamma_e, ctrl.c
    E = math.expm1(-ge * h)
    s_e, Z = state[:2], state[2:]
    return np.concatenate([s_e * (1.0 + E) + E * c * qt, Z + qt * h - (s_e + c * qt) * E / ge])


def simulate(case: Any, t_eval: np.ndarray) -> dict[str, np.ndarray]:  # case: results.Case on a drive
    """q, q_tilde, I_P, u_P (the controller's output) of the reference loop at the samples t_eval."""
    drive = case.extra["drive"]
    plant = {k: float(v) for k, v in case.plant_parameters.items()}
    cparams = {k: float(v) for k, v in case.controller_parameters.items()}
    h, n = float(case.h), int(case.n_steps)
    fns = model.numeric_functions()
    p = model.param_vector(plant)
    q0 = np.asarray(case.q0, dtype=float)
    I0 = np.array(fns["rled_hold"](q0, p)[0]).ravel()
    u_hold = np.array([plant["R[1]"], plant["R[2]"]]) * I0
    ctrl = OyaReference({**cparams, "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
    bits, sigma = int(drive.get("encoder_bits", 0)), float(drive.get("current_noise_A", 0.0))
    seed, delay = int(drive.get("noise_seed", 0)), int(drive.get("delay_samples", 0))
    u_amp, u_ctl = float(plant.get("u_max", 0.0)), float(cparams.get("u_max", 0.0))
    tau = list(case.extra.get("tau_dist", [0.0, 0.0]))
    rk4 = fns["rled_rk4"]
    m = substeps(plant, p, h)
    dt = h / m
    ref = case.reference()
    qd_all, qdd_all = (np.asarray(a) for a in ref.evaluate(np.arange(n + 1) * h))

    def sensed(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        I = x[4:6].copy()
        if sigma:
            I += sigma * np.array([gauss_at(seed, i, k) for i in range(2)])
        return encoder(x[0:2], bits), I

    x = np.concatenate([q0, np.zeros(2), I0])
    qm, Im = sensed(x, 0)
    state = ctrl.initial_state(qm, qd_all[0], Im)
    held = u_hold.copy()   # delay_samples = 1: u_bar until the first sample's voltage
    keep = np.rint(np.asarray(t_eval) / h).astype(np.int64)
    out = {"q": np.empty((keep.size, 2)), "I_P": np.empty((keep.size, 2)), "u_P": np.empty((keep.size, 2))}
    slot = {int(k): j for j, k in enumerate(keep)}
    for k in range(n + 1):
        qm, Im = sensed(x, k)
        u_cmd, _ = ctrl.output(state, qm, Im, qd_all[k], qdd_all[k])
        u_lim = np.clip(u_cmd, -u_ctl, u_ctl) if u_ctl > 0 else u_cmd
        u_out = held if delay else u_lim
        if k in slot:
            j = slot[k]
            out["q"][j], out["I_P"][j], out["u_P"][j] = x[0:2], x[4:6], u_out
        if k == n:
            break
        nxt = advance(ctrl, state, qm - qd_all[k], h)
        if u_ctl > 0:   # the controller's anti-windup: du/dZ < 0
            push = -(nxt[2:] - state[2:])
            frozen = ((u_cmd > u_ctl) & (push > 0)) | ((u_cmd < -u_ctl) & (push < 0))
            nxt[2:] = np.where(frozen, state[2:], nxt[2:])
        state, held = nxt, u_lim
        u_app = np.clip(u_out, -u_amp, u_amp) if u_amp > 0 else u_out
        for _ in range(m):
            x = np.array(rk4(x, u_app, tau, p, dt)).ravel()
        if not np.all(np.isfinite(x)):
            raise RuntimeError(f"{case.name}: the reference loop diverged at t = {(k + 1) * h:.6g} s")
    qd = qd_all[keep]
    return {"t": np.asarray(t_eval), "q": out["q"], "q_tilde": out["q"] - qd, "I_P": out["I_P"], "u_P": out["u_P"]}
