"""What a Dask worker runs: one sample at its betas, or one run with its recorded rows.

The worker gets the FMUs as bytes (``FmuBlob``, scattered once by the client) and writes each to
its own cache, ``$TMPDIR/harness-campaign-fmus/<sha256>.fmu`` (atomically, once per machine), so
no shared filesystem is assumed: the workers need this repository's ``harness`` (same Python
environment, kernels built by ./build.sh) and nothing else. A csv trajectory of the base
scenario is read from its path on the worker (give it on a shared path or use an exponential one).

Each run goes through ``harness.execution.planning.make_plans`` and ``case.simulate``: the very
code of ``harness run``, so a row's numbers equal a single run of that sample. Any exception of a
run becomes its status ("diverged" or "failed") with a one-line reason; the task itself fails only
when the FMU bytes it received fail their checks (``FmuBlob.path``).

A run computed is kept on its worker's machine (``kept_runs``: ``$TMPDIR/harness-campaign-runs/
<campaign>/``, or ``$HARNESS_RUN_CACHE``) until the client has every run of the campaign on disk
and calls ``forget_runs``: a client killed between a run's end and its write to OUT loses
nothing, the resumed campaign's task gets the kept record instead of simulating again. A kept
file is written atomically but without fsync (a few ms a run): one that a crash of the machine
left empty or cut is no record of its run, and the run is computed again. A run is
computed under a lock (flock of its file), so two workers of one machine never compute the same
run at once (a worker of a killed client still finishing it, and the resumed client's).
``$HARNESS_CAMPAIGN_JOURNAL``: a file to which each worker appends one line per run it simulates
(campaign, sample, beta, pid, seconds): the workers' own count of the work done.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

try:
    import fcntl
except ImportError:  # Windows: no lock (two workers of one machine may then compute a run twice)
    fcntl = None  # type: ignore[assignment]

from harness.execution import planning
from harness.execution.case import Simulated, simulate
from harness.execution.scenario import ScenarioError, from_dict
from harness.campaign.store import clean
from harness.output.results import atomic_write_bytes, atomic_write_text
from harness.system.errors import DivergenceError, InputError, MasterError
from harness.system.fmu import FmuFileError, check_fmu_bytes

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
        """The FMU on this machine's disk (written once, atomically), after the checks of an FMU
        file the harness opens (harness.system.fmu.check_archive: size, paths, links, DOCTYPE) on
        the bytes received, and with the sha256 they claim (InputError otherwise)."""
        p = fmu_cache() / f"{self.sha256}.fmu"
        if p in _VERIFIED:
            return p
        if hashlib.sha256(self.data).hexdigest() != self.sha256:
            raise InputError(f"the FMU received ({len(self.data)} bytes) is not the one sent (sha256 differs)")
        try:
            check_fmu_bytes(self.data, f"the FMU received (sha256 {self.sha256[:12]})")
        except FmuFileError as exc:
            raise InputError(str(exc)) from None
        try:
            same = p.read_bytes() == self.data   # a file of that name but other bytes is replaced
        except OSError:
            same = False
        if not same:
            p.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(p, self.data)
        _VERIFIED.add(p)
        return p


_VERIFIED: set[Path] = set()   # this process's checked FMU files


def fmu_cache() -> Path:
    return Path(os.environ.get("HARNESS_FMU_CACHE") or Path(tempfile.gettempdir()) / "harness-campaign-fmus")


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


def campaign_key(spec: Any, plant: FmuBlob, controller: FmuBlob) -> str:
    """What decides a campaign's runs: its spec's digest and both FMUs' sha256."""
    return hashlib.sha256(f"{spec.digest()} {plant.sha256} {controller.sha256}".encode()).hexdigest()[:24]


def kept_runs(key: str) -> Path:
    """The folder of the runs this machine's workers computed for the campaign `key`."""
    root = Path(os.environ.get("HARNESS_RUN_CACHE") or Path(tempfile.gettempdir()) / "harness-campaign-runs")
    return root / key


def forget_runs(key: str) -> None:
    """Remove the kept runs of campaign `key` (the client has them all on disk)."""
    shutil.rmtree(kept_runs(key), ignore_errors=True)


@contextmanager
def run_lock(path: Path) -> Iterator[None]:
    """Held while one run is read from its kept file or computed into it (released by the
    kernel when the process dies)."""
    path.parent.mkdir(parents=True, exist_ok=True)   # (each time: another client's forget_runs may run)
    if fcntl is None:
        yield
        return
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def journal(key: str, sample: int, beta: float, seconds: float) -> None:
    """One line in $HARNESS_CAMPAIGN_JOURNAL (when set) per run simulated; one write of an
    O_APPEND file, so the lines of concurrent workers do not mix."""
    path = os.environ.get("HARNESS_CAMPAIGN_JOURNAL")
    if not path:
        return
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, f"{key} {sample} {beta!r} {os.getpid()} {seconds:.3f}\n".encode())
    finally:
        os.close(fd)


def kept_record(path: Path, sample: int, beta: float) -> str | None:
    """The text of a kept run's file, or None when there is none or it is not whole: a record
    of that sample and beta (the file is written without fsync, so a crash of the machine may
    leave it empty or cut; the run is then computed again)."""
    try:
        text = path.read_text(encoding="utf-8")
        rec = json.loads(text)
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("sample") != sample or rec.get("beta") != beta:
        return None
    return text


def run_sample(task: Task, plant: FmuBlob, controller: FmuBlob) -> list[dict[str, Any]]:
    """Every beta of one sample: one record per run (the key: sample, beta), each the JSON of
    the run's kept file (computed now, or kept from an earlier task of the same run). FMU bytes
    that fail FmuBlob.path's checks fail the task (InputError: the campaign stops with it)."""
    p, c = plant.path(), controller.path()
    key = campaign_key(task.spec, plant, controller)
    folder = kept_runs(key)
    out: list[dict[str, Any]] = []
    consts = None
    for beta in task.betas:
        kept = folder / f"s{task.sample:07d}_beta{float(beta)!r}.json"
        with run_lock(kept):
            text = kept_record(kept, task.sample, float(beta))
            if text is None:
                t0 = time.perf_counter()
                rec, sim, plan = one_run(task.spec, task.values, beta, p, c)
                rec = {"sample": task.sample, "beta": float(beta), **rec}
                if sim is not None and task.bound:
                    if consts is None:  # once per sample: the plant is the same for every beta
                        from harness.paper import bound
                        consts = bound.bound_constants(
                            {k: float(v) for k, v in sim.summary["plant_parameters"].items()}, round(rho_d1(sim), 12))
                    rec.update(bound_terms(sim, consts))
                if sim is not None and task.theorem2:
                    rec.update(hypotheses(sim, plan))
                text = json.dumps(clean(rec), sort_keys=True) + "\n"
                try:
                    atomic_write_text(kept, text, durable=False)   # read back through kept_record
                except OSError:
                    pass   # a kept copy only spares a resume the work; the record goes to the client
                journal(key, task.sample, float(beta), time.perf_counter() - t0)
        out.append(json.loads(text))
    if task.bound:
        bound_check(out)
    return out


def run_samples_of(tasks: tuple[Task, ...], plant: FmuBlob, controller: FmuBlob) -> list[list[dict[str, Any]]]:
    """run_sample of each task, in order: several samples in one Dask task (the records of the
    samples a worker had finished before it died are kept runs: the task sent again reads them)."""
    return [run_sample(t, plant, controller) for t in tasks]


def bound_check(records: list[dict[str, Any]]) -> None:
    """The bound check of the paper's checks, per sample: delta does not grow with beta."""
    from harness.paper.checks import DELTA_GROWTH_TOL, Q_RES
    ok = sorted((r for r in records if "delta" in r), key=lambda r: r["beta"])
    if not ok:
        return
    first = float(ok[0]["delta"])   # float(): a non-finite value is its repr in JSON ("inf")
    for r in ok:
        r["bound_ok"] = bool(float(r["delta"]) <= (1 + DELTA_GROWTH_TOL) * first
                             + float(r["eps_q"]) * r["beta"] * Q_RES**2)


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
