"""Planning: one CasePlan per (initial-error case, beta) of a scenario, with the step the
coupling scheme's policy chooses from the FMUs themselves (h_lim needs gamma_I, which the
controller computes at initialisation)."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from harness import coupling as registry
from harness.execution.scenario import Scenario, case_name, drive_parameters, refuse_sampled
from harness.system import trajectory as trajmod
from harness.system.errors import InputError
from harness.system.pair import Coupled, initialise
from harness.system.plan import CasePlan

DEG = math.pi / 180.0


def make_plans(scenario: Scenario, out_dir: Path, plant_path: str | Path, controller_path: str | Path,
               trajectory_file: str | None = None, coupling: str | None = None,
               loop: str | None = None, prepared: bool = True) -> list[CasePlan]:
    """coupling: a registered scheme (else the scenario's step.coupling, else the default);
    loop: "c" (default: the C kernel) or "python" (the reference loop); else $HARNESS_LOOP;
    prepared False: the plans without their step policy (prepare_pair() of each is the caller's)."""
    d = scenario.data
    name = coupling or d["step"].get("coupling") or registry.DEFAULT
    registry.scheme(name)
    loop = loop or os.environ.get("HARNESS_LOOP") or "c"
    if loop not in registry.LOOPS:
        raise InputError(f"loop {loop!r}: expected one of {', '.join(registry.LOOPS)}")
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
    drive = dict(d.get("drive", {}))
    if "sample_period_s" in drive:
        try:
            refuse_sampled(name, scenario.source)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    drive_plant, drive_controller = drive_parameters(drive)
    plans = []
    for case in d["cases"]:
        if "q_tilde0_deg" in case:
            qt0_deg = list(case["q_tilde0_deg"])
            q0 = (q_d0 + np.asarray(qt0_deg) * DEG).tolist()
        else:
            q0 = (np.asarray(case["q0_deg"]) * DEG).tolist()
            qt0_deg = ((np.asarray(q0) - q_d0) / DEG).tolist()
        for beta in d["betas"]:
            cname = case_name(case["name"], beta)
            plans.append(CasePlan(
                index=len(plans), name=cname, group=case["name"], beta=float(beta),
                q_tilde0_deg=[float(x) for x in qt0_deg], q0=[float(x) for x in q0],
                q_d0=q_d0.tolist(), T=float(d["T"]),
                plant_path=str(plant_path), controller_path=str(controller_path),
                plant_overrides={**d["plant"], **drive_plant, "q0[1]": q0[0], "q0[2]": q0[1]},
                controller_overrides={**d["controller"], **drive_controller, "beta": float(beta)},
                tau_dist=list(d["tau_dist"]), trajectory_spec=dict(spec), trajectory_base=base,
                trajectory_description=desc, divergence=dict(d["divergence"]),
                h_requested=d["step"]["h"], h_fraction=d["step"]["h_fraction"],
                allow_unstable=d["step"]["allow_unstable"], max_rows=d["recording"]["max_rows"],
                max_dt=d["recording"]["max_dt"], log_per_decade=d["recording"]["log_per_decade"],
                csv=str(Path(out_dir) / f"{cname}.csv"), coupling=name, loop=loop, step=dict(d["step"]),
                drive=drive))
    if prepared:
        for plan in plans:
            prepare(plan)
    return plans


def prepare(plan: CasePlan) -> CasePlan:
    """The scheme's step policy for the plan (initialises the FMUs once)."""
    prepare_pair(plan).free()
    return plan


def prepare_pair(plan: CasePlan) -> Coupled:
    """The scheme's step policy for the plan, and the initialised pair it was computed on (the
    caller's: a run in the same process can start from it, case.simulate(plan, pair=...), instead
    of initialising the FMUs a second time)."""
    cp = initialise(plan, "_plan")
    try:
        plan.gamma_I, plan.warnings = cp.gamma_I, list(cp.warnings)
        sch = registry.scheme(plan.coupling)
        sch.plan(plan, cp)
        # a step above the controller's own limit: its warning (or, with strict_step, its error)
        # before the run, in its words
        if sch.fixed_steps and plan.h > cp.controller_parameters.get("h_lim_hat", math.inf):
            plan.warnings += [f"{plan.name}: the controller FMU: {m}" for m in cp.controller_step_messages(plan.h)]
    except BaseException:
        cp.free()
        raise
    return cp
