"""``python -m harness bench --only campaign``: the campaign engine measured.

All in one run on the same runs (the example spec of harness.campaign.spec.example: m_e, R[1], q_tilde(0) sampled, betas 2 and
10, Newton coupling, no analysis), times of the runs alone (the cluster already started):

  dask_1      Dask LocalCluster, 1 worker process
  dask_2      Dask LocalCluster, 2 worker processes (the default on this machine)
  sweep_2     the forked sweep (harness.execution.sweep.run_sweep, 2 jobs) on the same runs'
              plans, planned in the parent first (planning time reported apart and included)

Ratios: dask_1 / dask_2 (the scaling) and dask_2 / sweep_2 (Dask's overhead). Then, unless
--campaign-full 0, the acceptance run: ``python -m harness campaign`` of the spec with
--campaign-full samples (default 1000: 2000 runs) as a subprocess, analysis included, wall time.
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from harness.campaign import engine, run as crun, spec as spec_mod, store
from harness.campaign.worker import FmuBlob, plan_of
from harness.execution.sweep import run_sweep
from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT, ROOT



def _dask(spec_path: Path, out: Path, workers: int) -> float:
    opts = crun.Options(spec=str(spec_path), out=out, plant=str(DEFAULT_PLANT), controller=str(DEFAULT_CONTROLLER),
                        workers=workers, progress=False, analyse=False)
    spec = crun.load(opts)
    blobs = (FmuBlob.of(opts.plant), FmuBlob.of(opts.controller))
    store.prepare(out, {"digest": spec.digest(), "fmus": {"plant": blobs[0].sha256, "controller": blobs[1].sha256}})
    with engine.client(None, workers) as c:
        c.run(lambda: None)  # every worker up
        t0 = time.perf_counter()
        crun.run_samples(opts, spec, blobs, c)
        return time.perf_counter() - t0


def _sweep(spec_path: Path, out: Path, jobs: int) -> tuple[float, float]:
    """(planning s, sweep s) of the same runs through the forked sweep."""
    opts = crun.Options(spec=str(spec_path), out=out, plant=str(DEFAULT_PLANT), controller=str(DEFAULT_CONTROLLER),
                        workers=jobs)
    spec = crun.load(opts)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    plans = []
    for i, vals in enumerate(spec.sample_values()):
        for beta in spec.betas:
            p = plan_of(spec, vals, beta, DEFAULT_PLANT, DEFAULT_CONTROLLER)
            p.index, p.name, p.csv = len(plans), f"s{i}_b{beta:g}", str(out / f"s{i}_b{beta:g}.csv")
            plans.append(p)
    t1 = time.perf_counter()
    run_sweep(plans, jobs, progress=False)
    return t1 - t0, time.perf_counter() - t1


def run_campaign_bench(samples: int, full: int, log: Callable[[str], None]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="campaign-bench-") as tmp:
        work = Path(tmp)
        spec = work / "spec.toml"
        spec.write_text(spec_mod.example(samples))
        res: dict[str, Any] = {"samples": samples, "runs": 2 * samples}
        res["dask_1_s"] = _dask(spec, work / "d1", 1)
        log(f"campaign bench: dask 1 worker {res['dask_1_s']:.1f} s")
        res["dask_2_s"] = _dask(spec, work / "d2", 2)
        log(f"campaign bench: dask 2 workers {res['dask_2_s']:.1f} s")
        res["sweep_2_planning_s"], res["sweep_2_runs_s"] = _sweep(spec, work / "sw", 2)
        res["sweep_2_s"] = res["sweep_2_planning_s"] + res["sweep_2_runs_s"]
        log(f"campaign bench: forked sweep 2 jobs {res['sweep_2_s']:.1f} s (planning {res['sweep_2_planning_s']:.1f} s)")
        res["scaling_dask_1_over_2"] = res["dask_1_s"] / res["dask_2_s"]
        res["overhead_dask_2_over_sweep_2"] = res["dask_2_s"] / res["sweep_2_s"]
        res["overhead_dask_2_over_sweep_2_runs_only"] = res["dask_2_s"] / res["sweep_2_runs_s"]
        if full > 0:
            spec_full = work / "full.toml"
            spec_full.write_text(spec_mod.example(full))
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "harness", "campaign", str(spec_full), "-o", str(work / "full"),
                                "--no-progress"], cwd=ROOT, capture_output=True, text=True)
            res["full"] = {"samples": full, "runs": 2 * full, "wall_s": time.perf_counter() - t0,
                           "exit": r.returncode, "stdout": r.stdout.strip().splitlines()[-6:]}
            log(f"campaign bench: {full} samples ({2 * full} runs), analysis included: {res['full']['wall_s']:.1f} s, "
                f"exit {r.returncode}")
        res["note"] = "times of the runs alone; the cluster start (a few s) is not included"
        return res
