"""What a Dask worker runs: one sample at its betas, or one run with its recorded rows.

The worker gets the FMUs as bytes (``FmuBlob``, scattered once by the client) and writes each to
its own cache, ``$TMPDIR/harness-campaign-fmus/<sha256>.fmu`` (atomically, once per machine), so
no shared filesystem is assumed: the workers need this repository's ``harness`` (same Python
environment, kernels built by ./build.sh) and nothing else. A csv trajectory of the base
scenario is read from its path on the worker (give it on a shared path or use an exponential one).

Each run goes through ``harness.execution.planning.make_plans`` and ``case.simulate``: the very
code of ``harness run``, so a row's numbers equal a single run of that sample. Any exception of a
run becomes its status ("diverged" or "failed") with a one-line reason; the task itself never fails.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.execution import planning
from harness.execution.case import Simulated, simulate
from harness.execution.scenario import ScenarioError, from_dict
from harness.output.results import atomic_write_bytes
from harness.system.errors import DivergenceError, MasterError

@dataclass(frozen=True)
class FmuBlob:
    """An FMU's bytes and their sha256 (what the workers receive)."""

    sha256: str
    data: bytes

    @classmethod
    def of(cls, path: str | Path) -> "FmuBlob":
        data = Path(path).read_bytes()
        return cls(hashlib.sha256(data).hexdigest(), data)

    def path(self) -> Path:
        """The FMU on this machine's disk (written once, atomically)."""
        folder = Path(os.environ.get("HARNESS_FMU_CACHE") or Path(tempfile.gettempdir()) / "harness-campaign-fmus")
        folder.mkdir(parents=True, exist_ok=True)
        p = folder / f"{self.sha256}.fmu"
        if not p.is_file() or p.stat().st_size != len(self.data):
            atomic_write_bytes(p, self.data)
        return p


@dataclass(frozen=True)
class Task:
    """One sample: its index, its values (one per column), the betas to run, the spec's
    scenario maker (spec.Spec) and what to compute besides the run."""

    sample: int
    values: tuple[float, ...]
    betas: tuple[float, ...]
    spec: Any
    bound: bool
    theorem2: bool


def plan_of(spec: Any, values: list[float] | tuple[float, ...], beta: float, plant: Path, controller: Path,
            prepared: bool = True) -> Any:
    d = spec.scenario(list(values), beta)
    scen = from_dict(d, "campaign", Path(spec.base_dir) if spec.base_dir else None)
    return planning.make_plans(scen, Path(tempfile.gettempdir()), plant, controller, coupling=spec.coupling,
                               prepared=prepared)[0]


def metrics(sim: Simulated) -> dict[str, Any]:
    s = sim.summary
    ex = s["extrema"]
    out: dict[str, Any] = {
        "max_q_tilde_deg": float(ex["max_q_tilde_norm_deg"]),
        "t_max_q_tilde_s": float(ex["t_max_q_tilde_norm"]),
        "q_tilde_T_deg": float(ex["q_tilde_norm_T_deg"]),
        "peak_u_P_V": float(max(ex["peak_abs_u_P"])),
        "peak_I_P_A": float(max(ex["peak_abs_I_P"])),
    }
    for k in ("saturated_fraction", "u_P_rms_V", "max_q_tilde_late_deg"):   # on a drive
        if k in s:
            out[k] = s[k]
    for k, v in sorted(s.get("counts", {}).items()):
        out[f"count.{k}"] = int(v)
    return out


def bound_terms(sim: Simulated, consts: Any) -> dict[str, float]:
    """eps_q, V(0) and the smallest delta of (40) for one finished run (as the checks compute it)."""
    from harness.paper import bound
    from harness.system.layout import COLUMNS
    s, rows = sim.summary, sim.rows
    col = {c: i for i, c in enumerate(COLUMNS)}
    plant = {k: float(v) for k, v in s["plant_parameters"].items()}
    qt0 = np.radians(np.asarray(s["q_tilde0_deg"], dtype=float))
    qdd0 = [float(rows[0, col["q_d_dot[1]"]]), float(rows[0, col["q_d_dot[2]"]])]
    V0 = bound.initial_lyapunov(plant, np.asarray(s["q0"], dtype=float), qt0, consts, qdd0, s["beta"])
    t = np.append(rows[:, col["t"]], s["extrema"]["t_max_q_tilde_norm"])
    n = np.append(rows[:, col["q_tilde_norm"]], s["extrema"]["max_q_tilde_norm"])
    return {"eps_q": consts.eps_q, "V0": V0, "delta": bound.smallest_delta(t, n, s["beta"], consts.eps_q, V0)}


def rho_d1(sim: Simulated) -> float:
    from harness.system.layout import COLUMNS
    col = {c: i for i, c in enumerate(COLUMNS)}
    r = sim.rows
    return float(np.max(np.hypot(r[:, col["q_d_dot[1]"]], r[:, col["q_d_dot[2]"]])))


def hypotheses(sim: Simulated, plan: Any) -> dict[str, Any]:
    """Theorem 2's hypotheses (35)-(38) for this run's plant, design and initial error."""
    from harness.paper import theorem2
    from harness.system.layout import COLUMNS
    s = sim.summary
    col = {c: i for i, c in enumerate(COLUMNS)}
    consts = theorem2.all_constants(s["plant_parameters"], s["controller_parameters"], plan.make_trajectory(), s["T"])
    qdd0 = np.array([float(sim.rows[0, col["q_d_dot[1]"]]), float(sim.rows[0, col["q_d_dot[2]"]])])
    rows = theorem2.hypothesis_rows(consts, s["controller_parameters"],
                                    [("sample", np.radians(np.asarray(s["q_tilde0_deg"], dtype=float)), qdd0)])
    ok_default, ok_all = theorem2.verdict(rows)
    failing = sorted({r["gain"] for r in rows if r["default"] and not r["holds"]})
    return {"thm2_default": ok_default, "thm2_every_reading": ok_all, "thm2_failing": " ".join(failing)}


def one_run(spec: Any, values: tuple[float, ...], beta: float, plant: Path, controller: Path
            ) -> tuple[dict[str, Any], Simulated | None, Any]:
    """(record, simulated or None, plan or None): status ok, diverged or failed with its reason."""
    plan = None
    try:
        plan = plan_of(spec, values, beta, plant, controller, prepared=False)
        sim = simulate(plan, pair=planning.prepare_pair(plan))   # one initialisation for both
    except DivergenceError as exc:
        return {"status": "diverged", "reason": one_line(exc)}, None, plan
    except (MasterError, ScenarioError) as exc:
        return {"status": "failed", "reason": one_line(exc)}, None, plan
    except Exception as exc:  # noqa: BLE001 (a run's failure is its status, the campaign goes on)
        return {"status": "failed", "reason": one_line(f"{type(exc).__name__}: {exc}")}, None, plan
    return {"status": "ok", "reason": "", **metrics(sim)}, sim, plan


def one_line(exc: Any) -> str:
    return " ".join(str(exc).split())[:300]


def run_sample(task: Task, plant: FmuBlob, controller: FmuBlob) -> list[dict[str, Any]]:
    """Every beta of one sample: one record per run (the key: sample, beta)."""
    p, c = plant.path(), controller.path()
    out: list[dict[str, Any]] = []
    consts = None
    for beta in task.betas:
        rec, sim, plan = one_run(task.spec, task.values, beta, p, c)
        rec = {"sample": task.sample, "beta": float(beta), **rec}
        if sim is not None and task.bound:
            if consts is None:  # once per sample: the plant is the same for every beta
                from harness.paper import bound
                consts = bound.bound_constants({k: float(v) for k, v in sim.summary["plant_parameters"].items()},
                                               round(rho_d1(sim), 12))
            rec.update(bound_terms(sim, consts))
        if sim is not None and task.theorem2:
            rec.update(hypotheses(sim, plan))
        out.append(rec)
    if task.bound:
        bound_check(out)
    return out


def bound_check(records: list[dict[str, Any]]) -> None:
    """The bound check of the paper's checks, per sample: delta does not grow with beta."""
    from harness.paper.checks import DELTA_GROWTH_TOL, Q_RES
    ok = sorted((r for r in records if "delta" in r), key=lambda r: r["beta"])
    if not ok:
        return
    first = ok[0]["delta"]
    for r in ok:
        r["bound_ok"] = bool(r["delta"] <= (1 + DELTA_GROWTH_TOL) * first + r["eps_q"] * r["beta"] * Q_RES**2)


def run_with_rows(spec: Any, values: tuple[float, ...], beta: float, plant: FmuBlob, controller: FmuBlob,
                  extra: bool = True) -> dict[str, Any]:
    """One run with its recorded rows (for the worst runs' figures), its bound terms and hypotheses."""
    rec, sim, plan = one_run(spec, values, beta, plant.path(), controller.path())
    rec = {"beta": float(beta), "values": list(values), **rec}
    if sim is None:
        return rec
    if extra:
        from harness.paper import bound
        consts = bound.bound_constants({k: float(v) for k, v in sim.summary["plant_parameters"].items()},
                                       round(rho_d1(sim), 12))
        rec.update(bound_terms(sim, consts))
        rec.update(hypotheses(sim, plan))
    rec["rows"] = sim.rows
    return rec
