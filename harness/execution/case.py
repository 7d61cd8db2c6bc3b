"""One case: the pair initialised, the scheme run with the shared observers, the summary entry.

The execution (libcosim's sense) drives the coupling scheme and its observers: the divergence
guard first (so that a runaway block is not recorded), then the extrema, the recorder and the
progress. Every scheme gets the same observers and writes the same summary fields.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from harness import coupling
from harness.observe.observers import (DivergenceGuard, DriveStats, Extrema, Observers, ProgressReporter,
                                       Recorder, StepRecorder, TimeRecorder)
from harness.output.results import write_csv
from harness.system.errors import RunError
from harness.system.pair import Coupled, initialise
from harness.system.plan import CasePlan


@dataclass
class Simulated:
    summary: dict[str, Any]
    rows: np.ndarray   # recorded rows, layout.COLUMNS


def recorder(plan: CasePlan, fixed_steps: bool, every_step: bool = False) -> Recorder:
    if fixed_steps:
        return StepRecorder(1 if every_step else plan.stride, plan.n_steps, plan.log_per_decade)
    return TimeRecorder(plan.T, plan.max_rows, plan.max_dt, plan.log_per_decade, every_step)


def observers(plan: CasePlan, cp: Coupled, progress: Callable[[float], None] | None = None,
              record_every_step: bool = False) -> tuple[Observers, Recorder]:
    sch = coupling.scheme(plan.coupling)
    rec = recorder(plan, sch.fixed_steps, record_every_step)
    guard = DivergenceGuard(plan.name, cp.runaway_limits(plan.divergence), sch.divergence_hint(plan))
    drive = [DriveStats(float(plan.drive.get("u_max_V", 0.0)), plan.T)] if plan.drive else []
    obs = Observers(guard, Extrema(), *drive, rec, ProgressReporter(progress, plan.n_steps, plan.T, sch.fixed_steps))
    return obs, rec


def simulate(plan: CasePlan, progress: Callable[[float], None] | None = None,
             record_every_step: bool = False, pair: Coupled | None = None, **run_options: Any) -> Simulated:
    """Run one case; the recorded rows and the summary entry (without writing anything).
    pair: the pair planning.prepare_pair initialised for this plan (run from it and freed),
    else a new one; run_options: passed to the scheme's run (a test's block_hook)."""
    sch = coupling.scheme(plan.coupling)
    t_wall = time.perf_counter()
    cp = initialise(plan, f"_{plan.index}") if pair is None else pair
    try:
        h_lim = sch.limit(cp)
        if abs(h_lim - plan.h_lim) > 1e-12 * plan.h_lim:
            raise RunError(f"{plan.name}: h_lim changed between planning and running ({plan.h_lim} vs {h_lim})")
        obs, rec = observers(plan, cp, progress, record_every_step)
        try:
            ran = sch.run(cp, plan, obs, **run_options)
        except RunError as exc:   # what the FMUs warned of first belongs with the failure
            said = cp.fmu_warnings()
            if said:
                raise type(exc)(f"{exc} (after the FMUs' warnings: {'; '.join(said)})") from None
            raise
        seen = obs.summary()
    finally:
        warnings = cp.fmu_warnings()
        cp.free()
    wall = time.perf_counter() - t_wall
    rows = rec.rows()
    n_steps = ran.get("n_steps", plan.n_steps)
    summary = {
        "name": plan.name, "group": plan.group, "beta": plan.beta, "q_tilde0_deg": plan.q_tilde0_deg,
        "h": ran.get("h", plan.h), "h_lim": plan.h_lim, "coupling": plan.coupling, "loop": plan.loop,
        "h_note": plan.step_note, "n_steps": n_steps, "T": plan.T, "t_end": ran["t_end"], "wall_s": wall,
        "us_per_step": wall / max(1, n_steps) * 1e6, "stride": seen["stride"], "rows": int(rows.shape[0]),
        "csv": Path(plan.csv).name, "plant_parameters": cp.plant_parameters,
        "controller_parameters": cp.controller_parameters, "q0": plan.q0, "q_d0": plan.q_d0,
        "u_bar": cp.u_hold, "I_P0": [cp.y0["I_P[1]"], cp.y0["I_P[2]"]], "tau_dist": plan.tau_dist,
        "trajectory": plan.trajectory_description, "extrema": seen["extrema"],
        "runaway_limits": cp.runaway_limits(plan.divergence), "warnings": warnings[:50],
        "h_first": ran["h_first"], "h_max": ran["h_max"], "counts": {"rejections": 0, "restarts": 0, **ran["counts"]},
        "tolerance": ran.get("tolerance"),   # an error-controlled scheme's tolerance (else None)
    }
    if plan.drive:
        summary["drive"] = dict(plan.drive)
        summary.update({k: v for k, v in seen["drive"].items() if k != "rows_after_settling"})
    return Simulated(summary, rows)


def run_case(plan: CasePlan, progress: Callable[[float], None] | None = None,
             rows: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Simulate one case and write its CSV (atomically); the summary entry. rows: a mapping
    that gets the recorded rows too, by case name (the CSV's numbers: repr round-trips)."""
    sim = simulate(plan, progress)
    write_csv(plan.csv, sim.rows)
    if rows is not None:
        rows[plan.name] = sim.rows
    return sim.summary
