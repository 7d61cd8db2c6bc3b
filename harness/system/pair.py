"""The RLED pair: the plant and controller FMUs, checked, connected and initialised.

Connections (by name; ``CONNECTIONS``)::

    plant.q[i]    -> controller.q[i]        plant.I_P[i] -> controller.I_P[i]
    controller.u_P[i] -> plant.u_P[i]       reference q_d(t), q_d_dot(t) -> controller.q_d[i], q_d_dot[i]
    plant.u_hold[i] -> controller.u_bar[i]  (once, at initialisation)

Initialisation, in the paper's order: the plant is instantiated with its parameters and q0,
initialised (it then rests at q0, held by u_hold = R I_P(0)); its outputs are read in
initialisation mode; the controller gets beta, its parameters and u_bar = u_hold, enters
initialisation mode, gets its inputs at t = 0 (q(0), I_P(0), q_d(0), q_d_dot(0)) and latches
them when it exits initialisation mode.

Either FMU may be FMI 2.0 or FMI 3.0 (harness.system.fmu.Fmu speaks both), a mixed pair too: the
variable names, value references, causalities and units are the same in both versions.

Runaway limits (``Coupled.runaway_limits``): the divergence guard's bounds on |I_P|, |u_P|, |q|,
the scenario's absolute ones or scale_factor x the initial scale, whichever is larger.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from harness.system.errors import InputError, RunError
from harness.system.fmu import REAL_TYPES, Fmu, FmuFileError, load
from harness.system.layout import CTRL_IN, CTRL_OUT, PLANT_OUT, SENSED
from harness.system.plan import CasePlan

PLANT_ID = "rled_plant"
CONTROLLER_ID = "oya_controller"

CONNECTIONS = [("plant", "q[1]", "controller", "q[1]"), ("plant", "q[2]", "controller", "q[2]"),
               ("plant", "I_P[1]", "controller", "I_P[1]"), ("plant", "I_P[2]", "controller", "I_P[2]"),
               ("controller", "u_P[1]", "plant", "u_P[1]"), ("controller", "u_P[2]", "plant", "u_P[2]")]
PLANT_NEEDS = {"input": ["u_P[1]", "u_P[2]", "tau_dist[1]", "tau_dist[2]"],
               "output": list(PLANT_OUT) + ["u_hold[1]", "u_hold[2]"],
               "parameter": ["q0[1]", "q0[2]", "L[1]", "L[2]", "R[1]", "R[2]"]}
CONTROLLER_NEEDS = {"input": list(CTRL_IN), "output": list(CTRL_OUT),
                    "parameter": ["beta", "u_bar[1]", "u_bar[2]"],
                    "calculatedParameter": ["gamma_s", "gamma_e", "gamma_I", "rho_Pm_hat"]}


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
        for c, names in need.items():  # the same names and causalities in FMI 2.0 and 3.0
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
    return {"path": str(Path(fmu.path).resolve()), "fmiVersion": md.fmiVersion,
            "modelIdentifier": md.coSimulation.modelIdentifier, "guid": md.guid, "version": md.version,
            "generationDateAndTime": md.generationDateAndTime,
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
    """The double-valued variables of a causality (type Real in FMI 2.0, Float64 in FMI 3.0)."""
    return [v.name for v in fmu.model_description.modelVariables
            if v.causality == causality and v.type in REAL_TYPES]


def fmi_call(fmu: Fmu, what: str, fn: Callable[[], Any], exc_type: type = InputError) -> Any:
    """fn(), with a failing FMI call turned into one line naming the call and the FMU's message."""
    try:
        return fn()
    except Exception:  # fmpy raises FMICallException (or OSError from ctypes)
        raise exc_type(f"{fmu.path.name}: {what} failed: {fmu.last_error()}") from None


@dataclass
class Coupled:
    """Both FMUs, initialised in the paper's order and ready to step from t = 0."""

    plant: Fmu
    controller: Fmu
    y0: dict[str, float]
    u_hold: list[float]
    plant_parameters: dict[str, float]
    controller_parameters: dict[str, float]
    gamma_I: float
    u0: list[float]
    warnings: list[str] = field(default_factory=list)

    @property
    def L(self) -> list[float]:
        return [self.plant_parameters["L[1]"], self.plant_parameters["L[2]"]]

    @property
    def R(self) -> list[float]:
        return [self.plant_parameters["R[1]"], self.plant_parameters["R[2]"]]

    def runaway_limits(self, div: dict[str, float]) -> dict[str, float]:
        """The effective limits: the absolute ones or scale_factor x the initial scale."""
        f = div.get("scale_factor", 100.0)
        du = max(abs(self.u0[i] - self.u_hold[i]) for i in range(2))
        R = min(self.R)
        I0 = max(abs(self.y0["I_P[1]"]), abs(self.y0["I_P[2]"]))
        return {"max_abs_u_P": max(div["max_abs_u_P"], f * max(abs(u) for u in self.u0)),
                "max_abs_I_P": max(div["max_abs_I_P"], f * (I0 + du / (max(self.gamma_I, 0.0) + R))),
                "max_abs_q": div["max_abs_q"]}

    def fmu_warnings(self) -> list[str]:
        return list(dict.fromkeys(str(r) for f in (self.plant, self.controller) for r in f.log if r.status == 1))

    def controller_step_messages(self, h: float) -> list[str]:
        """What the controller logs (Warning and above) at a first step of h from t = 0: its own
        stability warning (h above h_lim_hat), before the run. The step is undone (FMU state) and its
        log lines dropped, so the run starts as if it had not been taken. InputError when the step
        fails (strict_step: the controller refuses a step above h_lim_hat)."""
        C = self.controller
        state = fmi_call(C, C.function_name("get_state"), C.get_fmu_state, RunError)
        n = len(C.log)
        try:
            try:
                C.do_step(0.0, h)
            except Exception:  # noqa: BLE001 (fmpy's FMICallException): the FMU logged why
                raise InputError(f"{C.path.name}: {C.function_name('step')}(0, {h:g}) failed: "
                                 f"{C.last_error()}") from None
            return [str(r) for r in C.log[n:] if r.status >= 1]
        finally:
            del C.log[n:]
            fmi_call(C, C.function_name("set_state"), lambda: C.set_fmu_state(state), RunError)
            C.free_fmu_state(state)

    def free(self) -> None:
        for f in (self.controller, self.plant):
            try:
                f.terminate()
            except Exception:  # noqa: BLE001 (already in error state: free anyway)
                pass
            try:
                f.free()
            except Exception:  # noqa: BLE001
                pass


def set_parameters(fmu: Fmu, kind: str, values: dict[str, float]) -> None:
    known = set(parameter_names(fmu))
    for k in values:
        if k not in known:
            raise InputError(f"{kind} parameter '{k}': the {kind} FMU has no such parameter "
                             f"(it has {', '.join(sorted(known))})")
    for k, v in values.items():
        fmi_call(fmu, f"setting the {kind} parameter {k} = {v!r}", lambda k=k, v=v: fmu.set({k: v}))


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
        missing = [n for n in SENSED if plan.drive and n not in P.vr]
        if missing:
            raise InputError(f"{P.path}: a drive needs the plant FMU's measured outputs; it has no {missing[0]}")
        # the plant: parameters (true plant unless overridden) and q0, at rest holding q0
        set_parameters(P, "plant", plan.plant_overrides)
        fmi_call(P, P.function_name("setup_experiment"), lambda: P.setup_experiment(0.0))
        fmi_call(P, f"{P.function_name('enter_initialization')} (plant parameters refused?)",
                 P.enter_initialization_mode)
        fmi_call(P, "setting tau_dist", lambda: P.set({"tau_dist[1]": plan.tau_dist[0], "tau_dist[2]": plan.tau_dist[1]}))
        read = PLANT_OUT + ("u_hold[1]", "u_hold[2]") + (SENSED if plan.drive else ())
        y0 = dict(zip(read, P.get(list(read))))
        fmi_call(P, P.function_name("exit_initialization"), P.exit_initialization_mode)
        u_hold = [y0["u_hold[1]"], y0["u_hold[2]"]]
        pnames = parameter_names(P)
        plant_parameters = dict(zip(pnames, P.get(pnames)))
        # the controller: beta, parameters (nominal unless overridden), u_bar from the plant
        set_parameters(C, "controller", {**plan.controller_overrides,
                                         "u_bar[1]": u_hold[0], "u_bar[2]": u_hold[1]})
        fmi_call(C, C.function_name("setup_experiment"), lambda: C.setup_experiment(0.0))
        fmi_call(C, f"{C.function_name('enter_initialization')} (controller parameters refused?)",
                 C.enter_initialization_mode)
        traj = plan.make_trajectory()
        qd0, qdd0 = traj(0.0)
        # on a drive the controller latches what the sensors measure, as it reads them afterwards
        q_in, I_in = ("q_m", "I_m") if plan.drive else ("q", "I_P")
        fmi_call(C, "setting the inputs at t = 0", lambda: C.set({
            "q[1]": y0[f"{q_in}[1]"], "q[2]": y0[f"{q_in}[2]"], "I_P[1]": y0[f"{I_in}[1]"], "I_P[2]": y0[f"{I_in}[2]"],
            "q_d[1]": float(qd0[0]), "q_d[2]": float(qd0[1]),
            "q_d_dot[1]": float(qdd0[0]), "q_d_dot[2]": float(qdd0[1])}))
        fmi_call(C, C.function_name("exit_initialization"), C.exit_initialization_mode)
        u0 = C.get(["u_P[1]", "u_P[2]"])
        cnames = parameter_names(C) + parameter_names(C, "calculatedParameter")
        controller_parameters = dict(zip(cnames, C.get(cnames)))
        cp = Coupled(P, C, y0, u_hold, plant_parameters, controller_parameters,
                     controller_parameters["gamma_I"], u0)
        cp.warnings = cp.fmu_warnings()
        return cp
    except BaseException:
        for f in (C, P):
            try:
                f.free()
            except Exception:  # noqa: BLE001
                pass
        raise


def current_loop_limit(L: list[float], R: list[float], gamma_I: float,
                       term: Callable[[float, float], float]) -> float:
    """min over joints of (L_i/R_i) term(gamma_I, R_i), over the joints with gamma_I > R_i (inf when none):
    the form of every explicit scheme's step limit (harness/coupling/explicit.py)."""
    out = math.inf
    for Li, Ri in zip(L, R):
        if gamma_I > Ri:
            out = min(out, (Li / Ri) * term(gamma_I, Ri))
    return out
