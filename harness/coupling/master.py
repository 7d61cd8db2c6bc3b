"""The co-simulation master: the plant and controller FMUs coupled by fmpy at FMU2Slave level.

Connections (by name; ``CONNECTIONS``)::

    plant.q[i]    -> controller.q[i]        plant.I_P[i] -> controller.I_P[i]
    controller.u_P[i] -> plant.u_P[i]       reference q_d(t), q_d_dot(t) -> controller.q_d[i], q_d_dot[i]
    plant.u_hold[i] -> controller.u_bar[i]  (once, at initialisation)

Order (Gauss-Seidel, from the declared dependencies in ModelStructure): the plant's outputs do
not depend on its inputs (``dependencies=""``), the controller's ``u_P`` depends on all of its
inputs. So at each communication point t_k = k h (computed as k * h, never accumulated):

    1. read the plant's outputs y(t_k) = q, q_dot, I_P
    2. set q, I_P and the reference q_d(t_k), q_d_dot(t_k) on the controller (the reference is
       sampled at t_k, like the measurements)
    3. read the controller's u_P(t_k) (direct feedthrough: computed from the inputs just set)
    4. set u_P(t_k) on the plant
    5. step the controller and the plant from t_k to t_k + h (inputs held: a zero-order hold)

This is a sampled-data loop with a zero-order hold on every signal that crosses the interface.

Stability of the explicit coupling. The loop closes a current feedback u = -gamma_I I around the
armature L dI/dt = -R I + u through the hold. Over one step the current then moves by
I_{k+1} = (e^{-Rh/L} - (gamma_I/R)(1 - e^{-Rh/L})) I_k; the factor stays above -1 only for

    h < h_lim = min over joints of (L_i / R_i) ln((gamma_I + R_i) / (gamma_I - R_i)),

L, R the PLANT's (true) values and gamma_I the controller's calculated parameter (read after its
initialisation). About 10 us at beta = 2, 4 us at beta = 4, 0.8 us at beta = 10. (When
gamma_I <= R the current loop sets no limit: h_lim = inf and the default h is DEFAULT_H_NO_LIMIT.)
The default step is h_fraction * h_lim (0.5), rounded DOWN to T / n with n an integer. A
requested h above h_lim is refused (InputError) unless allow_unstable is set.

Initialisation, in the paper's order: the plant is instantiated with its parameters and q0,
initialised (it then rests at q0, held by u_hold = R I_P(0)); its outputs are read in
initialisation mode; the controller gets beta, its parameters and u_bar = u_hold, enters
initialisation mode, gets its inputs at t = 0 (q(0), I_P(0), q_d(0), q_d_dot(0)) and latches
them when it exits initialisation mode.

Divergence. After each block of steps the master checks every recorded quantity: a non-finite
value, |I_P| > max_abs_I_P, |u_P| > max_abs_u_P or |q| > max_abs_q stops the run with a
DivergenceError naming the first time and quantity; an FMU call returning Error or Fatal stops
it with an RunError naming the time, the call and the FMU's message.

The hot loop calls the FMUs' fmi2GetReal/fmi2SetReal/fmi2DoStep (fmpy's ctypes functions of the
FMU2Slave) with precomputed value-reference arrays and pointers into one block buffer, so every
value at every step lands in a numpy array without Python copying; the decimated recording is
then taken with numpy per block. Two implementations of the block, selected by CasePlan.loop:
"c" (default) the C kernel harness/coupling/kernels/fastloop.c through harness/fastloop.py, which gets the
same function pointers, components, value references, h and k0, makes exactly the same FMI
calls in the same order into the same buffer, and while stepping also copies the reference in
and takes each column's max |value| (for the divergence check and the peaks) and every row's
||q_tilde|| with its argmax, with numpy's operations (no contraction); "python" the reference
loop in this file (py_block), which takes those with numpy per block. Both give bitwise the
same results (tests/test_fastpath.py), and a failing call is reported identically by both (row,
call index 0..5, status).

Jacobi coupling (CasePlan.coupling = "jacobi"; default "gauss-seidel"), libcosim's scheme: at
t_k the plant gets the u_P the controller gives from its state at t_k and its inputs of t_{k-1}
(read before its inputs are updated; at t_0 this is u_P(0)), so the controller's answer to the
measurement y(t_k) reaches the plant one step late; the buffer still records the controller's
u_P after its inputs of t_k are set. The current
then follows the two-step recursion I_{k+1} = a I_k - b I_{k-1}, a = e^{-Rh/L},
b = (gamma_I/R)(1 - a), stable iff b < 1:

    h < h_lim_J = min_i (L_i/R_i) ln(gamma_I/(gamma_I - R_i))   (about L/gamma_I, half of h_lim)

(h_limit_jacobi). For a Jacobi plan h_lim IS h_lim_J: the default h is h_fraction * h_lim_J and a
requested h above it is refused.
"""
from __future__ import annotations

import ctypes
import hashlib
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from harness.system import trajectory as trajmod
from harness.system.fmu import Fmu, FmuFileError, load
from harness.output.results import COLUMNS, write_csv
from harness.execution.scenario import case_name

from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT, ROOT  # noqa: F401 (re-exported)
PLANT_ID = "rled_plant"
CONTROLLER_ID = "oya_controller"

DEG = math.pi / 180.0
BLOCK = 8192                 # steps per block of the hot loop
DEFAULT_H_NO_LIMIT = 1e-4    # default h when gamma_I <= R (no current-loop limit)
MAX_STEPS = 2_000_000_000

PLANT_OUT = ("q_dot[1]", "q_dot[2]", "q[1]", "q[2]", "I_P[1]", "I_P[2]")
CTRL_IN = ("q[1]", "q[2]", "I_P[1]", "I_P[2]", "q_d[1]", "q_d[2]", "q_d_dot[1]", "q_d_dot[2]")
CTRL_OUT = ("u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]")
PLANT_IN = ("u_P[1]", "u_P[2]")
# the block buffer, one row per step: plant outputs | reference | controller outputs
BUF_COLS = PLANT_OUT + CTRL_IN[4:] + CTRL_OUT
W = len(BUF_COLS)                              # 14
OFF_PLANT_OUT, OFF_CTRL_IN, OFF_CTRL_OUT = 0, 2, 10  # CTRL_IN[0:4] are PLANT_OUT[2:6]
_I = {n: i for i, n in enumerate(BUF_COLS)}
# CSV column order (results.COLUMNS) from buffer columns
CSV_FROM_BUF = [_I[n] for n in COLUMNS[1:-1]]

CONNECTIONS = [("plant", "q[1]", "controller", "q[1]"), ("plant", "q[2]", "controller", "q[2]"),
               ("plant", "I_P[1]", "controller", "I_P[1]"), ("plant", "I_P[2]", "controller", "I_P[2]"),
               ("controller", "u_P[1]", "plant", "u_P[1]"), ("controller", "u_P[2]", "plant", "u_P[2]")]
PLANT_NEEDS = {"input": ["u_P[1]", "u_P[2]", "tau_dist[1]", "tau_dist[2]"],
               "output": list(PLANT_OUT) + ["u_hold[1]", "u_hold[2]"],
               "parameter": ["q0[1]", "q0[2]", "L[1]", "L[2]", "R[1]", "R[2]"]}
CONTROLLER_NEEDS = {"input": list(CTRL_IN), "output": list(CTRL_OUT),
                    "parameter": ["beta", "u_bar[1]", "u_bar[2]"],
                    "calculatedParameter": ["gamma_s", "gamma_e", "gamma_I", "rho_Pm_hat"]}


class MasterError(Exception):
    """Base of the master's errors; the message is one line."""


class InputError(MasterError):
    """Bad input: missing/corrupt/wrong FMU, bad parameter, step above the limit (exit 2)."""


class RunError(MasterError):
    """The simulation failed: an FMU returned an error (exit 1)."""


class DivergenceError(RunError):
    """The closed loop diverged: a non-finite or runaway value (exit 1)."""


# ------------------------------------------------------------------------------------ the FMUs

def open_fmu(path: str | Path, kind: str, instance_name: str, logging_on: bool = False) -> Fmu:
    """Load and instantiate the plant or the controller FMU, checking that it is the right one."""
    expected = PLANT_ID if kind == "plant" else CONTROLLER_ID
    other = CONTROLLER_ID if kind == "plant" else PLANT_ID
    try:
        fmu = load(path, instance_name, logging_on=logging_on)
    except FmuFileError as exc:
        raise InputError(f"{kind} FMU: {exc}") from None
    md = fmu.model_description
    mi = md.coSimulation.modelIdentifier
    try:
        if mi != expected:
            hint = (f"this is the {'controller' if kind == 'plant' else 'plant'} FMU: are --plant and "
                    f"--controller swapped?" if mi == other else "not the FMU this harness couples")
            raise InputError(f"{path}: given as the {kind} FMU but its modelIdentifier is '{mi}', "
                             f"expected '{expected}' ({hint})")
        need = PLANT_NEEDS if kind == "plant" else CONTROLLER_NEEDS
        caus = {v.name: v.causality for v in md.modelVariables}
        for c, names in need.items():
            for n in names:
                if n not in caus:
                    raise InputError(f"{path}: the {kind} FMU has no variable '{n}' ({c}) that the harness connects")
                if caus[n] != c:
                    raise InputError(f"{path}: the {kind} FMU's '{n}' has causality '{caus[n]}', expected '{c}'")
    except InputError:
        fmu.free()
        raise
    return fmu


def feedthrough(fmu: Fmu, outputs: tuple[str, ...]) -> set[str]:
    """Inputs that the given outputs depend on, from ModelStructure (undeclared = all inputs)."""
    md = fmu.model_description
    inputs = {v.name for v in md.modelVariables if v.causality == "input"}
    dep: set[str] = set()
    by_name = {u.variable.name: u for u in md.outputs}
    for o in outputs:
        u = by_name.get(o)
        if u is None or u.dependencies is None:
            dep |= inputs
        else:
            dep |= {v.name for v in u.dependencies if v.name in inputs}
    return dep


def coupling_order(plant: Fmu, controller: Fmu) -> tuple[str, str]:
    """Gauss-Seidel order from the declared dependencies: the FMU without feedthrough first."""
    p_ft = feedthrough(plant, ("q[1]", "q[2]", "I_P[1]", "I_P[2]")) & {"u_P[1]", "u_P[2]"}
    c_ft = feedthrough(controller, ("u_P[1]", "u_P[2]")) & set(CTRL_IN[:4])
    if p_ft and c_ft:
        raise InputError(f"{plant.path}: the plant's outputs q, I_P depend on its inputs {sorted(p_ft)} and the "
                         f"controller's u_P on its inputs: an algebraic loop this explicit master cannot order")
    if p_ft:
        raise InputError(f"{plant.path}: the plant declares direct feedthrough from {sorted(p_ft)}: this master "
                         f"steps the plant first and needs outputs without feedthrough")
    return ("plant", "controller")


def fmu_info(fmu: Fmu) -> dict[str, Any]:
    md = fmu.model_description
    return {"path": str(Path(fmu.path).resolve()), "modelIdentifier": md.coSimulation.modelIdentifier,
            "guid": md.guid, "version": md.version, "generationDateAndTime": md.generationDateAndTime,
            "sha256": hashlib.sha256(Path(fmu.path).read_bytes()).hexdigest()}


def check_fmus(plant_path: str | Path, controller_path: str | Path) -> dict[str, Any]:
    """Open both FMUs once (identity, variables, coupling order); their info for the summary."""
    p = open_fmu(plant_path, "plant", "plant_check")
    try:
        c = open_fmu(controller_path, "controller", "controller_check")
        try:
            order = coupling_order(p, c)
            return {"plant": fmu_info(p), "controller": fmu_info(c), "order": list(order)}
        finally:
            c.free()
    finally:
        p.free()


def parameter_names(fmu: Fmu, causality: str = "parameter") -> list[str]:
    return [v.name for v in fmu.model_description.modelVariables
            if v.causality == causality and v.type == "Real"]


def _last_error(fmu: Fmu) -> str:
    msgs = [r.message for r in fmu.log if r.status >= 2]
    return msgs[-1] if msgs else "no message from the FMU"


def _fmi(fmu: Fmu, what: str, fn: Callable[[], Any], exc_type: type = InputError) -> Any:
    try:
        return fn()
    except Exception as exc:  # fmpy raises FMICallException (or OSError from ctypes)
        raise exc_type(f"{fmu.path.name}: {what} failed: {_last_error(fmu)}") from None


# -------------------------------------------------------------------------------------- planning

@dataclass
class CasePlan:
    """Everything one worker needs to run one case (picklable)."""

    index: int
    name: str
    group: str
    beta: float
    q_tilde0_deg: list[float]
    q0: list[float]
    q_d0: list[float]
    T: float
    plant_path: str
    controller_path: str
    plant_overrides: dict[str, float]
    controller_overrides: dict[str, float]
    tau_dist: list[float]
    trajectory_spec: dict[str, Any]
    trajectory_base: str | None
    trajectory_description: dict[str, Any]
    divergence: dict[str, float]
    h_requested: float | None
    h_fraction: float
    allow_unstable: bool
    max_rows: int
    max_dt: float
    log_per_decade: int = 100
    csv: str = ""
    h: float = 0.0
    h_lim: float = 0.0
    n_steps: int = 0
    stride: int = 1
    gamma_I: float = 0.0
    step_note: str = ""
    warnings: list[str] = field(default_factory=list)
    coupling: str = "gauss-seidel"   # or "jacobi", "newton" (COUPLINGS)
    newton_max_factor: float = 1000.0  # newton: the longest macro step, in h_lim ...
    newton_max_h: float | None = 3e-3  # ... and in s (None: no cap)
    newton_fixed: bool = False        # newton with step.h: every macro step h, the first one too
    loop: str = "c"                  # "c": the C kernel (harness/fastloop.py); "python": the reference loop

    def make_trajectory(self) -> trajmod.Trajectory:
        base = Path(self.trajectory_base) if self.trajectory_base else None
        return trajmod.from_spec(self.trajectory_spec, base)


def h_limit(L: list[float], R: list[float], gamma_I: float) -> float:
    """h_lim = min_i (L_i/R_i) ln((gamma_I + R_i)/(gamma_I - R_i)) (inf when gamma_I <= R_i)."""
    out = math.inf
    for Li, Ri in zip(L, R):
        if gamma_I > Ri:
            out = min(out, (Li / Ri) * math.log((gamma_I + Ri) / (gamma_I - Ri)))
    return out


def h_limit_jacobi(L: list[float], R: list[float], gamma_I: float) -> float:
    """The Jacobi coupling's limit h_J = min_i (L_i/R_i) ln(gamma_I/(gamma_I - R_i)) (inf when gamma_I <= R_i).

    With the plant fed u_P(t_{k-1}) = -gamma_I I_{k-1} the current obeys the two-step recursion
    I_{k+1} = a I_k - b I_{k-1}, a = e^{-Rh/L}, b = (gamma_I/R)(1 - a), i.e. z^2 - a z + b = 0.
    Both roots lie inside the unit circle iff |b| < 1 and |a| < 1 + b (Jury); with 0 < a < 1 and
    b > 0 that is b < 1, i.e. h < (L/R) ln(gamma_I/(gamma_I - R)); at the limit the roots are a
    complex pair of modulus sqrt(b) = 1 (an oscillation at the boundary). For gamma_I >> R this is
    about L/gamma_I, half the Gauss-Seidel limit (about 2 L/gamma_I).
    """
    out = math.inf
    for Li, Ri in zip(L, R):
        if gamma_I > Ri:
            out = min(out, (Li / Ri) * math.log(gamma_I / (gamma_I - Ri)))
    return out


def choose_step(T: float, h_lim: float, h_requested: float | None, h_fraction: float,
                allow_unstable: bool, what: str = "", coupling: str = "gauss-seidel") -> tuple[float, int, str]:
    """(h, n_steps, note): h = T / n <= the target, n an integer; InputError above h_lim
    (h_lim: the limit of the coupling scheme, h_limit or h_limit_jacobi)."""
    pre = f"{what}: " if what else ""
    scheme = "explicit" if coupling != "jacobi" else "Jacobi (plant fed u_P(t_{k-1}))"
    if h_requested is not None:
        if h_requested > h_lim and not allow_unstable:
            raise InputError(f"{pre}h = {h_requested:.6g} s is above the stability limit of the {scheme} "
                             f"coupling h_lim = {h_lim:.6g} s; use h <= {h_lim:.6g} s "
                             f"(or --allow-unstable-step to run it anyway)")
        target, note = h_requested, f"requested h = {h_requested:.6g} s"
    elif math.isfinite(h_lim):
        target, note = h_fraction * h_lim, f"{h_fraction:g} h_lim"
        if h_fraction > 1.0 and not allow_unstable:
            raise InputError(f"{pre}h = {h_fraction:g} h_lim = {target:.6g} s is above h_lim = {h_lim:.6g} s "
                             f"(use --allow-unstable-step to run it anyway)")
    else:
        target, note = DEFAULT_H_NO_LIMIT, f"no current-loop limit (gamma_I <= R): h = {DEFAULT_H_NO_LIMIT:g} s"
    n = max(1, math.ceil(T / target * (1.0 - 1e-12)))
    if n > MAX_STEPS:
        raise InputError(f"{pre}T / h = {T:g} / {target:.3g} needs {n:.3g} steps, more than {MAX_STEPS:.0e}")
    h = T / n
    if h != target:
        note += f", rounded down to T/{n}"
    return h, n, note


def log_indices(n: int, per_decade: int) -> np.ndarray:
    """About per_decade log-spaced step indices in 1 .. n (sorted, unique)."""
    if per_decade <= 0 or n < 1:
        return np.empty(0, dtype=np.int64)
    m = int(math.ceil(math.log10(n) * per_decade)) + 1 if n > 1 else 1
    return np.unique(np.round(np.logspace(0.0, math.log10(n), m)).astype(np.int64))


def recording_stride(T: float, h: float, max_rows: int, max_dt: float) -> int:
    dt = min(max_dt, T / max_rows)
    return max(1, int(math.floor(dt / h * (1.0 + 1e-9))))


def make_plans(scenario, out_dir: Path, plant_path: str | Path, controller_path: str | Path,
               trajectory_file: str | None = None, coupling: str | None = None,
               loop: str | None = None) -> list[CasePlan]:
    """One CasePlan per (initial-error case, beta), with h_lim and h from the FMUs themselves.

    coupling: "gauss-seidel" (default) or "jacobi" (else the scenario's step.coupling, if any);
    loop: "c" (default: the C kernel) or "python" (the reference loop); else $HARNESS_LOOP."""
    d = scenario.data
    coupling = coupling or d["step"].get("coupling") or "gauss-seidel"
    loop = loop or os.environ.get("HARNESS_LOOP") or "c"
    if coupling not in COUPLINGS:
        raise InputError(f"coupling {coupling!r}: expected one of {', '.join(COUPLINGS)}")
    if loop not in LOOPS:
        raise InputError(f"loop {loop!r}: expected one of {', '.join(LOOPS)}")
    spec = d["trajectory"]
    base = str(scenario.base_dir) if scenario.base_dir else None
    try:
        traj = trajmod.from_spec(spec, Path(base) if base else None)
    except trajmod.TrajectoryError as exc:
        raise InputError(str(exc)) from None
    if isinstance(traj, trajmod.CsvTrajectory):
        desc = traj.describe(file=trajectory_file or str(traj.path))
    else:
        desc = traj.describe()
    q_d0 = np.asarray(traj(0.0)[0], dtype=float)  # exactly what the controller gets at t = 0
    plans = []
    for case in d["cases"]:
        if "q_tilde0_deg" in case:
            qt0_deg = list(case["q_tilde0_deg"])
            q0 = (q_d0 + np.asarray(qt0_deg) * DEG).tolist()
        else:
            q0 = (np.asarray(case["q0_deg"]) * DEG).tolist()
            qt0_deg = ((np.asarray(q0) - q_d0) / DEG).tolist()
        for beta in d["betas"]:
            name = case_name(case["name"], beta)
            plans.append(CasePlan(
                index=len(plans), name=name, group=case["name"], beta=float(beta),
                q_tilde0_deg=[float(x) for x in qt0_deg], q0=[float(x) for x in q0],
                q_d0=q_d0.tolist(), T=float(d["T"]),
                plant_path=str(plant_path), controller_path=str(controller_path),
                plant_overrides={**d["plant"], "q0[1]": q0[0], "q0[2]": q0[1]},
                controller_overrides={**d["controller"], "beta": float(beta)},
                tau_dist=list(d["tau_dist"]), trajectory_spec=dict(spec), trajectory_base=base,
                trajectory_description=desc, divergence=dict(d["divergence"]),
                h_requested=d["step"]["h"], h_fraction=d["step"]["h_fraction"],
                allow_unstable=d["step"]["allow_unstable"], max_rows=d["recording"]["max_rows"],
                max_dt=d["recording"]["max_dt"], log_per_decade=d["recording"]["log_per_decade"], csv=str(Path(out_dir) / f"{name}.csv"),
                coupling=coupling, loop=loop, newton_max_factor=d["step"].get("newton_max_factor", 1000.0),
                newton_max_h=d["step"].get("newton_max_h", 3e-3)))
    for plan in plans:
        prepare(plan)
    return plans


# ------------------------------------------------------------------------------ initialisation

@dataclass
class Coupled:
    """Both FMUs, initialised in the paper's order and ready to step from t = 0."""

    plant: Fmu
    controller: Fmu
    y0: dict[str, float]
    u_hold: list[float]
    plant_parameters: dict[str, float]
    controller_parameters: dict[str, float]
    h_lim: float
    gamma_I: float
    u0: list[float]
    warnings: list[str] = field(default_factory=list)
    h_lim_jacobi: float = math.inf

    def limit(self, coupling: str) -> float:
        """The stability limit of the given coupling scheme."""
        return self.h_lim_jacobi if coupling == "jacobi" else self.h_lim

    def runaway_limits(self, div: dict[str, float]) -> dict[str, float]:
        """The effective limits: the absolute ones or scale_factor x the initial scale."""
        f = div.get("scale_factor", 100.0)
        du = max(abs(self.u0[i] - self.u_hold[i]) for i in range(2))
        R = min(self.plant_parameters["R[1]"], self.plant_parameters["R[2]"])
        I0 = max(abs(self.y0["I_P[1]"]), abs(self.y0["I_P[2]"]))
        return {"max_abs_u_P": max(div["max_abs_u_P"], f * max(abs(u) for u in self.u0)),
                "max_abs_I_P": max(div["max_abs_I_P"], f * (I0 + du / (max(self.gamma_I, 0.0) + R))),
                "max_abs_q": div["max_abs_q"]}

    def free(self) -> None:
        for f in (self.controller, self.plant):
            try:
                f.slave.terminate()
            except Exception:  # noqa: BLE001 (already in error state: free anyway)
                pass
            try:
                f.free()
            except Exception:  # noqa: BLE001
                pass


def _set_params(fmu: Fmu, kind: str, values: dict[str, float]) -> None:
    known = set(parameter_names(fmu))
    for k in values:
        if k not in known:
            close = sorted(known)
            raise InputError(f"{kind} parameter '{k}': the {kind} FMU has no such parameter "
                             f"(it has {', '.join(close)})")
    for k, v in values.items():
        _fmi(fmu, f"setting the {kind} parameter {k} = {v!r}", lambda k=k, v=v: fmu.set({k: v}))


def initialise(plan: CasePlan, instance_suffix: str = "", logging_on: bool = False) -> Coupled:
    """Load, parameterise and initialise both FMUs in the paper's order."""
    P = open_fmu(plan.plant_path, "plant", f"plant{instance_suffix}", logging_on)
    try:
        C = open_fmu(plan.controller_path, "controller", f"controller{instance_suffix}", logging_on)
    except BaseException:
        P.free()
        raise
    try:
        coupling_order(P, C)
        # the plant: parameters (true plant unless overridden) and q0, at rest holding q0
        _set_params(P, "plant", plan.plant_overrides)
        _fmi(P, "fmi2SetupExperiment", lambda: P.slave.setupExperiment(startTime=0.0))
        _fmi(P, "fmi2EnterInitializationMode (plant parameters refused?)", P.slave.enterInitializationMode)
        _fmi(P, "setting tau_dist", lambda: P.set({"tau_dist[1]": plan.tau_dist[0], "tau_dist[2]": plan.tau_dist[1]}))
        y0 = dict(zip(PLANT_OUT + ("u_hold[1]", "u_hold[2]"), P.get(list(PLANT_OUT) + ["u_hold[1]", "u_hold[2]"])))
        _fmi(P, "fmi2ExitInitializationMode", P.slave.exitInitializationMode)
        u_hold = [y0["u_hold[1]"], y0["u_hold[2]"]]
        pnames = parameter_names(P)
        plant_parameters = dict(zip(pnames, P.get(pnames)))
        # the controller: beta, parameters (nominal unless overridden), u_bar from the plant
        _set_params(C, "controller", {**plan.controller_overrides,
                                      "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
        _fmi(C, "fmi2SetupExperiment", lambda: C.slave.setupExperiment(startTime=0.0))
        _fmi(C, "fmi2EnterInitializationMode (controller parameters refused?)", C.slave.enterInitializationMode)
        traj = plan.make_trajectory()
        qd0, qdd0 = traj(0.0)
        _fmi(C, "setting the inputs at t = 0", lambda: C.set({
            "q[1]": y0["q[1]"], "q[2]": y0["q[2]"], "I_P[1]": y0["I_P[1]"], "I_P[2]": y0["I_P[2]"],
            "q_d[1]": float(qd0[0]), "q_d[2]": float(qd0[1]),
            "q_d_dot[1]": float(qdd0[0]), "q_d_dot[2]": float(qdd0[1])}))
        _fmi(C, "fmi2ExitInitializationMode", C.slave.exitInitializationMode)
        u0 = C.get(["u_P[1]", "u_P[2]"])
        cnames = parameter_names(C) + parameter_names(C, "calculatedParameter")
        controller_parameters = dict(zip(cnames, C.get(cnames)))
        gamma_I = controller_parameters["gamma_I"]
        L = [plant_parameters["L[1]"], plant_parameters["L[2]"]]
        R = [plant_parameters["R[1]"], plant_parameters["R[2]"]]
        warnings = [str(r) for f in (P, C) for r in f.log if r.status == 1]
        return Coupled(P, C, y0, u_hold, plant_parameters, controller_parameters,
                       h_limit(L, R, gamma_I), gamma_I, u0, warnings, h_limit_jacobi(L, R, gamma_I))
    except BaseException:
        for f in (C, P):
            try:
                f.free()
            except Exception:  # noqa: BLE001
                pass
        raise


def prepare(plan: CasePlan) -> CasePlan:
    """Fill in h_lim, h, n_steps and the recording stride (initialises the FMUs once)."""
    cp = initialise(plan, "_plan")
    try:
        plan.h_lim, plan.gamma_I, plan.warnings = cp.limit(plan.coupling), cp.gamma_I, list(cp.warnings)
    finally:
        cp.free()
    if plan.coupling == "newton" and plan.h_requested is not None:
        # a fixed macro step: the first step too (halved on non-convergence, then doubled back)
        plan.h = min(plan.h_requested, plan.T)
        plan.newton_fixed = True
        plan.n_steps = max(1, math.ceil(plan.T / plan.h))
        plan.step_note = (f"Newton, fixed macro step h = {plan.h:.6g} s = {plan.h / plan.h_lim:.4g} h_lim "
                          f"(halved where Newton does not converge)")
    elif plan.coupling == "newton":  # macro steps grow from h_lim to newton_max_factor h_lim (<= newton_max_h)
        cap = math.inf if plan.newton_max_h is None else plan.newton_max_h
        plan.h = min(plan.newton_max_factor * plan.h_lim, cap, plan.T)
        plan.n_steps = max(1, math.ceil(plan.T / plan.h))  # at least: the policy starts small
        plan.step_note = (f"Newton, macro steps from h_lim up to {plan.h / plan.h_lim:.4g} h_lim "
                          f"(min({plan.newton_max_factor:g} h_lim, {cap:g} s))")
    else:
        plan.h, plan.n_steps, plan.step_note = choose_step(plan.T, plan.h_lim, plan.h_requested, plan.h_fraction,
                                                           plan.allow_unstable, plan.name, plan.coupling)
    plan.stride = recording_stride(plan.T, plan.h, plan.max_rows, plan.max_dt)
    return plan


# ------------------------------------------------------------------------------------ the loop

_UNIT = {"q": "rad", "q_dot": "rad/s", "I_P": "A", "u_P": "V", "s_hat": "rad", "q_d": "rad", "q_d_dot": "rad/s"}


def _unit(col: str) -> str:
    return _UNIT.get(col.split("[")[0], "")


@dataclass
class Simulated:
    summary: dict[str, Any]
    rows: np.ndarray   # recorded rows, CSV column order


class _Failed(Exception):
    def __init__(self, j: int, call: int, who: Fmu, what: str, status: int) -> None:
        super().__init__(what)
        self.j, self.call, self.who, self.what, self.status = j, call, who, what, status


def simulate(plan: CasePlan, progress: Callable[[int], None] | None = None,
             record_every_step: bool = False) -> Simulated:
    """Run one case; the recorded rows and the summary entry (without writing anything)."""
    if plan.coupling == "newton":
        from harness.coupling import newton
        return newton.simulate(plan, h_first=plan.h if plan.newton_fixed else min(plan.h_lim, plan.h), h_max=plan.h,
                               record_every_step=record_every_step)
    t_wall = time.perf_counter()
    cp = initialise(plan, f"_{plan.index}")
    if abs(cp.limit(plan.coupling) - plan.h_lim) > 1e-12 * plan.h_lim:
        cp.free()
        raise RunError(f"{plan.name}: h_lim changed between planning and running "
                       f"({plan.h_lim} vs {cp.limit(plan.coupling)})")
    try:
        rows, ex = _loop(plan, cp, progress, 1 if record_every_step else plan.stride,
                         log_indices(plan.n_steps, plan.log_per_decade))
    finally:
        warnings = [str(r) for f in (cp.plant, cp.controller) for r in f.log if r.status == 1]
        cp.free()
    wall = time.perf_counter() - t_wall
    summary = {
        "name": plan.name, "group": plan.group, "beta": plan.beta, "q_tilde0_deg": plan.q_tilde0_deg,
        "h": plan.h, "h_lim": plan.h_lim, "coupling": plan.coupling, "loop": plan.loop, "h_note": plan.step_note, "n_steps": plan.n_steps, "T": plan.T,
        "t_end": plan.n_steps * plan.h, "wall_s": wall, "us_per_step": wall / plan.n_steps * 1e6,
        "stride": 1 if record_every_step else plan.stride, "rows": int(rows.shape[0]),
        "csv": Path(plan.csv).name, "plant_parameters": cp.plant_parameters,
        "controller_parameters": cp.controller_parameters, "q0": plan.q0, "q_d0": plan.q_d0,
        "u_bar": cp.u_hold, "I_P0": [cp.y0["I_P[1]"], cp.y0["I_P[2]"]], "tau_dist": plan.tau_dist,
        "trajectory": plan.trajectory_description, "extrema": ex,
        "runaway_limits": cp.runaway_limits(plan.divergence), "warnings": warnings[:50],
    }
    return Simulated(summary, rows)


def run_case(plan: CasePlan, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Simulate one case and write its CSV (atomically); the summary entry."""
    sim = simulate(plan, progress)
    write_csv(plan.csv, sim.rows)
    return sim.summary


_GETSET = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
_DOSTEP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)


def _raw(fmu: Fmu) -> tuple[Any, Any, Any]:
    """fmi2GetReal, fmi2SetReal, fmi2DoStep of the FMU2Slave's loaded library, as ctypes
    prototypes that take plain integer addresses: the same C functions fmpy calls, without
    ctypes' per-call pointer type checks (about 15 % of the loop's time)."""
    f = fmu.slave._functions  # fmpy's ctypes function objects of this FMU2Slave
    addr = {n: ctypes.cast(f[n], ctypes.c_void_p).value for n in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep")}
    return _GETSET(addr["fmi2GetReal"]), _GETSET(addr["fmi2SetReal"]), _DOSTEP(addr["fmi2DoStep"])


# the FMI calls of one step, by the index the loops report (0..5)
_CALLS = [lambda P, C: (P, "fmi2GetReal"), lambda P, C: (C, "fmi2SetReal"), lambda P, C: (C, "fmi2GetReal"),
          lambda P, C: (P, "fmi2SetReal"), lambda P, C: (C, "fmi2DoStep"), lambda P, C: (P, "fmi2DoStep")]
LOOPS = ("c", "python")
COUPLINGS = ("gauss-seidel", "jacobi", "newton")


def _loop(plan: CasePlan, cp: Coupled, progress: Callable[[int], None] | None,
          stride: int, log_k: np.ndarray,
          block_hook: Callable[[int, np.ndarray, Any], None] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    P, C = cp.plant, cp.controller
    n, h = plan.n_steps, plan.h
    traj = plan.make_trajectory()
    lim = cp.runaway_limits(plan.divergence)

    N = min(BLOCK, n + 1)
    buf = (ctypes.c_double * (N * W))()
    arr = np.ctypeslib.as_array(buf).reshape(N, W)
    base = ctypes.addressof(buf)
    # plain addresses into the block buffer, one per row (buf stays alive for the whole loop);
    # only the Python loop needs them
    rows_n = N if plan.loop == "python" else 0
    p_pout = [base + 8 * (W * j + OFF_PLANT_OUT) for j in range(rows_n)]
    p_cin = [base + 8 * (W * j + OFF_CTRL_IN) for j in range(rows_n)]
    p_cout = [base + 8 * (W * j + OFF_CTRL_OUT) for j in range(rows_n)]
    VR = ctypes.c_uint
    keep = [(VR * 6)(*P.vrs(PLANT_OUT)), (VR * 8)(*C.vrs(CTRL_IN)), (VR * 4)(*C.vrs(CTRL_OUT)),
            (VR * 2)(*P.vrs(PLANT_IN))]
    v_pout, v_cin, v_cout, v_pin = (ctypes.addressof(a) for a in keep)
    pget, pset, pstep = _raw(P)
    cget, cset, cstep = _raw(C)
    pc, cc = P.slave.component, C.slave.component
    jacobi = plan.coupling == "jacobi"
    u_prev = (ctypes.c_double * 2)()   # Jacobi: the u_P held for the plant over the next step
    a_uprev = ctypes.addressof(u_prev)

    def py_block(steps: int, m: int, tl: list[float]) -> _Failed | None:
        """The reference loop over one block (the C kernel makes exactly these calls)."""
        j = 0
        try:
            for j in range(steps):
                st = pget(pc, v_pout, 6, p_pout[j])
                if st > 1:
                    raise _Failed(j, 0, P, "fmi2GetReal", st)
                if jacobi:  # libcosim's scheme: u_P of the controller's state at t_k, inputs of t_(k-1)
                    st = cget(cc, v_cout, 2, a_uprev)
                    if st > 1:
                        raise _Failed(j, 2, C, "fmi2GetReal", st)
                    st = pset(pc, v_pin, 2, a_uprev)
                    if st > 1:
                        raise _Failed(j, 3, P, "fmi2SetReal", st)
                st = cset(cc, v_cin, 8, p_cin[j])
                if st > 1:
                    raise _Failed(j, 1, C, "fmi2SetReal", st)
                st = cget(cc, v_cout, 4, p_cout[j])
                if st > 1:
                    raise _Failed(j, 2, C, "fmi2GetReal", st)
                if not jacobi:
                    st = pset(pc, v_pin, 2, p_cout[j])
                    if st > 1:
                        raise _Failed(j, 3, P, "fmi2SetReal", st)
                t = tl[j]
                st = cstep(cc, t, h, 1)
                if st > 1:
                    raise _Failed(j, 4, C, "fmi2DoStep", st)
                st = pstep(pc, t, h, 1)
                if st > 1:
                    raise _Failed(j, 5, P, "fmi2DoStep", st)
            if steps < m:  # the final point t_n = T: outputs and u_P(T), no step
                j = m - 1
                st = pget(pc, v_pout, 6, p_pout[j])
                if st > 1:
                    raise _Failed(j, 0, P, "fmi2GetReal", st)
                st = cset(cc, v_cin, 8, p_cin[j])
                if st > 1:
                    raise _Failed(j, 1, C, "fmi2SetReal", st)
                st = cget(cc, v_cout, 4, p_cout[j])
                if st > 1:
                    raise _Failed(j, 2, C, "fmi2GetReal", st)
        except _Failed as f:
            return f
        return None

    kern = None
    if plan.loop == "c":
        from harness.coupling.kernels import fastloop
        try:
            kern = fastloop.Kernel(P.slave, C.slave, (P.vrs(PLANT_OUT), C.vrs(CTRL_IN), C.vrs(CTRL_OUT),
                                                      P.vrs(PLANT_IN)),
                                   W, (OFF_PLANT_OUT, OFF_CTRL_IN, OFF_CTRL_OUT, 0), h, jacobi)
        except fastloop.KernelError as exc:
            raise InputError(f"{plan.name}: {exc}") from None
        # the kernel copies the reference into the rows and takes the per-block abs-maxima and
        # ||q_tilde|| while stepping (the Python loop's numpy passes below, bitwise the same)
        kern.with_stats(_I["q_d[1]"], (_I["q[1]"], _I["q[2]"]), (_I["q_d[1]"], _I["q_d[2]"]), N)
        k_amax = np.ctypeslib.as_array(kern.amax)
        k_nrm = np.ctypeslib.as_array(kern.nrm)
    elif plan.loop != "python":
        raise InputError(f"{plan.name}: loop = {plan.loop!r}: expected 'c' or 'python'")

    i_q, i_qd, i_I, i_u = (_I["q[1]"], _I["q[2]"]), (_I["q_d[1]"], _I["q_d[2]"]), \
        (_I["I_P[1]"], _I["I_P[2]"]), (_I["u_P[1]"], _I["u_P[2]"])
    max_qt, t_max_qt = -1.0, 0.0
    peak_u = np.zeros(2)
    peak_I = np.zeros(2)
    kept: list[np.ndarray] = []
    qt_T = math.nan
    want = np.zeros(N, dtype=bool)   # the recorded rows of a block
    csv_cols = np.array(CSV_FROM_BUF, dtype=np.intp)
    # the divergence check's common case (_check_block): every checked column's max |value| within
    # its bound (False for NaN)
    chk_cols, chk_bound = _check_bounds(lim)

    k0 = 0
    while k0 <= n:
        k1 = min(k0 + N, n + 1)          # rows k0 .. k1-1; row n is the final point (no step)
        m = k1 - k0
        ks = np.arange(k0, k1, dtype=np.int64)
        ts = ks * h                      # t_k = k h, exactly as k * h
        steps = m if k1 <= n else m - 1  # full steps in this block
        blk = arr[:m]
        if kern is not None:
            qd, qdd = _reference(traj, ts)
            r = kern.block_stats(k0, m, steps, base, qd.ctypes.data, qdd.ctypes.data, m)
            failed = None if r is None else _Failed(int(r.j), int(r.call), *_CALLS[int(r.call)](P, C), int(r.status))
            amax, nrm, jm = k_amax, k_nrm[:m], int(kern.stats.j_max)
        else:
            qd, qdd = traj.evaluate(ts)
            arr[:m, 6:8] = qd
            arr[:m, 8:10] = qdd
            failed = py_block(steps, m, ts.tolist())
        valid = m if failed is None else failed.j
        if block_hook is not None:  # tests: the raw block buffer, before any check
            block_hook(k0, blk.copy(), None if failed is None else (failed.j, failed.call, failed.status))
        if kern is None:
            # one pass for the divergence check and the peaks: NaN propagates into the maxima
            amax = np.abs(blk[:valid, :W]).max(axis=0) if valid else np.zeros(W)
        # divergence: first offending row over the complete rows (and the valid part of the failed row)
        if failed is not None or not (amax[chk_cols] <= chk_bound).all():
            _check_block(plan, blk, ks, h, valid, failed, lim, amax)
        if failed is not None:
            t_f = float(ts[failed.j])
            raise RunError(f"{plan.name}: the {'plant' if failed.who is P else 'controller'} FMU's {failed.what} "
                           f"returned {'Fatal' if failed.status == 4 else 'Error'} at t = {t_f:.9g} s "
                           f"(step {k0 + failed.j}): {_last_error(failed.who)}")
        # extrema over every step of the block
        if kern is None:
            e1 = blk[:, i_q[0]] - blk[:, i_qd[0]]
            e2 = blk[:, i_q[1]] - blk[:, i_qd[1]]
            nrm = np.sqrt(e1 * e1 + e2 * e2)
            jm = int(np.argmax(nrm))
        if nrm[jm] > max_qt:
            max_qt, t_max_qt = float(nrm[jm]), float(ts[jm])
        peak_u = np.maximum(peak_u, amax[i_u[0]:i_u[1] + 1])
        peak_I = np.maximum(peak_I, amax[i_I[0]:i_I[1] + 1])
        if k1 == n + 1:
            qt_T = float(nrm[-1])
        # the decimated recording: every stride-th step, the log-spaced ones and the last one
        # (rows in order, each once: a mask over the block's rows)
        pick = want[:m]
        pick[:] = False
        pick[-k0 % stride::stride] = True
        pick[log_k[(log_k >= k0) & (log_k < k1)] - k0] = True
        if k1 == n + 1:
            pick[m - 1] = True
        sel = np.flatnonzero(pick)
        if sel.size:
            rec = np.empty((sel.size, len(COLUMNS)))
            rec[:, 0] = ts[sel]
            rec[:, 1:-1] = blk[sel[:, None], csv_cols]
            rec[:, -1] = nrm[sel]
            kept.append(rec)
        if progress is not None:
            progress(steps)
        k0 = k1
    rows = np.concatenate(kept) if kept else np.empty((0, len(COLUMNS)))
    ex = {"max_q_tilde_norm": max_qt, "t_max_q_tilde_norm": t_max_qt, "q_tilde_norm_T": qt_T,
          "peak_abs_u_P": peak_u.tolist(), "peak_abs_I_P": peak_I.tolist(),
          "max_q_tilde_norm_deg": math.degrees(max_qt), "q_tilde_norm_T_deg": math.degrees(qt_T)}
    return rows, ex


def _reference(traj: trajmod.Trajectory, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q_d and q_d_dot at the times ts as C-contiguous (2, len(ts)) arrays: bitwise
    traj.evaluate(ts) transposed (tests/test_fastpath.py). For the exponential trajectory its own
    formula (trajectory.py _formula) is evaluated with t as a row and q_d(0), q_f as columns: the
    same elementwise operations as evaluate(), without broadcasting a (len(t), 1) column against
    a (2,) row, which numpy runs with an inner loop of 2 (about 5x slower)."""
    if type(traj) is trajmod.ExponentialTrajectory:
        qd, qdd = traj._formula(ts.reshape(1, -1), np.exp, traj.q_d0.reshape(2, 1), traj.q_f.reshape(2, 1))
    else:
        qd, qdd = traj.evaluate(ts)
        qd, qdd = qd.T, qdd.T
    return np.ascontiguousarray(qd, dtype=float), np.ascontiguousarray(qdd, dtype=float)


_PLANT_COLS = list(range(0, 6))
_CTRL_COLS = list(range(10, 14))
_LIMITS = [("I_P", "max_abs_I_P", (_I["I_P[1]"], _I["I_P[2]"])),
           ("u_P", "max_abs_u_P", (_I["u_P[1]"], _I["u_P[2]"])),
           ("q", "max_abs_q", (_I["q[1]"], _I["q[2]"]))]


def _check_bounds(lim: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """(the checked buffer columns, each one's bound on |value|: its runaway limit or the largest
    double) for _check_block's common case."""
    cols = _PLANT_COLS + _CTRL_COLS
    bound = np.full(len(cols), np.finfo(float).max)
    for name, key, idx in _LIMITS:
        for i in idx:
            bound[cols.index(i)] = min(lim[key], bound[cols.index(i)])
    return np.array(cols, dtype=np.intp), bound


def _check_block(plan: CasePlan, blk: np.ndarray, ks: np.ndarray, h: float, valid: int,
                 failed: _Failed | None, lim: dict[str, float], amax: np.ndarray) -> None:
    """Raise DivergenceError at the first row with a non-finite or runaway value (amax: the
    block's max |value| per column over the valid rows, NaN where a NaN occurs)."""
    cols = _PLANT_COLS + _CTRL_COLS
    if failed is None:  # the common case first: every value finite and within its limit
        idx, bound = _check_bounds(lim)
        if (amax[idx] <= bound).all():  # False for NaN
            return
    full = blk[:valid, cols]
    bad = ~np.isfinite(full)
    for name, key, idx in _LIMITS:
        for i in idx:
            with np.errstate(invalid="ignore"):
                bad[:, cols.index(i)] |= np.abs(full[:, cols.index(i)]) > lim[key]
    rows = np.nonzero(bad.any(axis=1))[0]
    cand: list[tuple[int, int]] = []
    if rows.size:
        r = int(rows[0])
        cand.append((r, cols[int(np.nonzero(bad[r])[0][0])]))
    elif failed is not None:
        # the failed row: the plant outputs are valid if the failure came after reading them,
        # the controller outputs if after reading those
        ctrl_from = 4 if plan.coupling == "jacobi" else 3  # Jacobi's call 3 comes before the controller row
        part = (_PLANT_COLS if failed.call >= 1 else []) + (_CTRL_COLS if failed.call >= ctrl_from else [])
        r = failed.j
        for c in part:
            v = blk[r, c]
            key = next((k for nm, k, idx in _LIMITS if c in idx), None)
            if not math.isfinite(v) or (key is not None and abs(v) > lim[key]):
                cand.append((r, c))
                break
    if not cand:
        return
    r, c = cand[0]
    v = float(blk[r, c])
    col = BUF_COLS[c]
    t = float(ks[r]) * h
    key = next((k for nm, k, idx in _LIMITS if c in idx), None)
    if not math.isfinite(v):
        what = f"{col} = {v!r} (not finite)"
    else:
        what = f"|{col}| = {abs(v):.4g} {_unit(col)} exceeds the runaway limit {lim[key]:.4g} {_unit(col)}"
    hint = ""
    if plan.h > plan.h_lim:
        hint = f"; h = {plan.h:.4g} s is {plan.h / plan.h_lim:.3g} x h_lim = {plan.h_lim:.4g} s"
    raise DivergenceError(f"{plan.name}: diverged at t = {t:.9g} s (step {int(ks[r])}): {what}{hint}")


def plan_dict(plan: CasePlan) -> dict[str, Any]:
    return asdict(plan)
