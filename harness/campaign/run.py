"""``python -m harness campaign SPEC -o OUT``: the samples on Dask, then the analysis.

1. The spec is read and checked against both FMUs (unknown parameter, a range outside the FMU's
   allowed range, negative samples: CampaignError, exit 2, before anything runs).
2. OUT/campaign.json is written (or checked: same digest and FMUs, else refused); the runs on
   disk are skipped, the others are sent to the cluster one task per sample (every missing beta
   of that sample; the bound's constants, when asked for, computed once per sample), up to
   MAX_BATCH consecutive ones in one Dask task (batch_size).
3. Each finished run is written to OUT/runs/ (atomically) before it is counted.
4. With every run on disk: samples.csv, the worst-case search (worst_case.json, kept on resume),
   the worst runs re-run with their rows, the figures, summary.json and report.md.
"""
from __future__ import annotations

import json
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from harness.campaign import engine, store
from harness.campaign.spec import METRICS, CampaignError, Spec, parse, read
from harness.campaign.worker import FmuBlob, Task, campaign_key, forget_runs, run_samples_of, run_with_rows
from harness.campaign.worst import search
from harness.output.results import atomic_write_text
from harness.system.errors import InputError
from harness.system.fmu import REAL_TYPES, fmi_version
from harness.system.pair import open_fmu


@dataclass
class Options:
    spec: str
    out: Path
    plant: str
    controller: str
    workers: int
    scheduler: str | None = None
    tls: engine.Tls | None = None  # the client's certificates for a tls:// scheduler
    coupling: str | None = None
    bound: bool | None = None
    theorem2: bool | None = None
    progress: bool | None = None
    analyse: bool = True           # False: only the samples (samples.csv), no search, figures, report
    log: Callable[[str], None] = print


def fmu_parameters(path: str, kind: str) -> dict[str, dict[str, float]]:
    """{name: {start, min, max}} of the FMU's Real (FMI 3.0: Float64) parameters."""
    fmu = open_fmu(path, kind, f"{kind}_campaign")
    try:
        out = {}
        for v in fmu.variables("parameter"):
            if v.type not in REAL_TYPES:
                continue
            lo = float(v.min) if v.min is not None else -float("inf")
            hi = float(v.max) if v.max is not None else float("inf")
            out[v.name] = {"start": float(v.start) if v.start is not None else 0.0, "min": lo, "max": hi}
        return out
    finally:
        fmu.free()


def load(opts: Options) -> Spec:
    raw, base_dir = read(opts.spec)
    if opts.bound is not None or opts.theorem2 is not None:
        a = dict(raw.get("analysis", {})) if isinstance(raw.get("analysis", {}), dict) else {}
        if opts.bound is not None:
            a["bound"] = opts.bound
        if opts.theorem2 is not None:
            a["theorem2"] = opts.theorem2
        raw = {**raw, "analysis": a}
    try:
        params = {"plant": fmu_parameters(opts.plant, "plant"), "controller": fmu_parameters(opts.controller, "controller")}
    except InputError as exc:
        raise CampaignError(str(exc)) from None
    return parse(raw, str(opts.spec), base_dir, params, opts.coupling)


def pending(opts: Options, spec: Spec) -> tuple[list[Task], int]:
    """The tasks of the runs not on disk (one per sample: its missing betas) and the count of
    the runs on disk."""
    values = spec.sample_values()
    have = store.finished(opts.out)
    tasks = []
    for i, vals in enumerate(values):
        missing = tuple(b for k, b in enumerate(spec.betas) if (i, k) not in have)
        if missing:
            tasks.append(Task(i, tuple(vals), missing, spec, bool(spec.analysis["bound"]), bool(spec.analysis["theorem2"])))
    skipped = sum(1 for i in range(len(values)) for k in range(len(spec.betas)) if (i, k) in have)
    return tasks, skipped


MAX_BATCH = 8          # samples in one Dask task at most
BATCHES_PER_THREAD = 8  # and at least this many tasks per worker thread, so that the workers finish together


def batch_size(n_tasks: int, threads: int) -> int:
    """Samples per Dask task: the scheduler's and the client's work for a task (about 3 ms of CPU,
    on the machine of the local cluster's workers) spread over several samples, while every
    worker thread still gets BATCHES_PER_THREAD tasks or more (one sample each for a small campaign)."""
    return max(1, min(MAX_BATCH, n_tasks // (BATCHES_PER_THREAD * max(1, threads))))


def run_samples(opts: Options, spec: Spec, blobs: tuple[FmuBlob, FmuBlob], c: Any, tasks: list[Task],
                skipped: int) -> int:
    """The runs of `tasks` onto disk; the number of runs written."""
    total = spec.samples * len(spec.betas)
    bar = engine.Bar(total, skipped, opts.progress)
    k_of = {b: k for k, b in enumerate(spec.betas)}
    written = [0]

    def on_result(batch: tuple[Task, ...], results: list[list[dict[str, Any]]]) -> None:
        for records in results:
            for r in records:
                store.write_run(opts.out, k_of[r["beta"]], r)
                written[0] += 1
                bar.add(1)

    digest = spec.digest()[:12]
    size = batch_size(len(tasks), sum(c.nthreads().values()))
    batches = [tuple(tasks[i:i + size]) for i in range(0, len(tasks), size)]
    try:
        engine.map_tasks(c, run_samples_of, batches, blobs,
                         lambda b: f"campaign-{digest}-samples-{b[0].sample}-{b[-1].sample}", on_result)
    finally:
        bar.close()
    # every run is on disk: the workers' kept copies are no longer needed (a worker that cannot
    # be reached keeps its own in its temporary folder)
    c.run(forget_runs, campaign_key(spec, *blobs), on_error="ignore")
    return written[0]


def metric_of(r: dict[str, Any], metric: str) -> float:
    v = r.get(metric)
    return float(v) if r.get("status") == "ok" and isinstance(v, (int, float)) else -float("inf")


def worst_runs(records: list[dict[str, Any]], metric: str, n: int) -> list[dict[str, Any]]:
    """The n runs with the largest metric (diverged and failed runs first: they are the worst)."""
    bad = [r for r in records if r.get("status") != "ok"]
    ok = sorted((r for r in records if r.get("status") == "ok"), key=lambda r: (-metric_of(r, metric), r["sample"], r["beta"]))
    return (bad + ok)[:n]


def worst_case(opts: Options, spec: Spec, records: list[dict[str, Any]], blobs: tuple[FmuBlob, FmuBlob],
               c: Any) -> dict[str, Any] | None:
    """The search of the box from the worst samples (kept in worst_case.json for a resume)."""
    wc = spec.worst_case
    if not spec.dims or wc["starts"] == 0 or wc["max_evals"] == 0:
        return None
    path = opts.out / "worst_case.json"
    if path.is_file():
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if doc.get("digest") == spec.digest():
                return doc
        except (OSError, ValueError):
            pass
    units = spec.unit_points()
    ok = [r for r in records if r.get("status") == "ok"]
    starts = [{"sample": r["sample"], "beta": r["beta"], "u": units[r["sample"]].tolist(),
               "value": metric_of(r, wc["metric"])} for r in worst_runs(ok, wc["metric"], wc["starts"])]
    found: list[dict[str, Any]] = []
    engine.map_tasks(c, _search_task, [(spec, s, wc["metric"], wc["max_evals"]) for s in starts], blobs,
                     lambda t: f"campaign-{spec.digest()[:12]}-search-{t[1]['sample']}-{t[1]['beta']!r}",
                     lambda t, res: found.append(res))
    found.sort(key=lambda x: (-x["value"], x["start_sample"]))
    doc = {"digest": spec.digest(), "metric": wc["metric"], "searches": found, "best": found[0] if found else None}
    atomic_write_text(path, json.dumps(store.clean(doc), indent=1) + "\n")
    return doc


def _search_task(t: tuple[Any, ...], plant: FmuBlob, controller: FmuBlob) -> dict[str, Any]:
    spec, start, metric, max_evals = t
    return search(spec, start, metric, max_evals, plant, controller)


def _rows_task(t: tuple[Any, ...], plant: FmuBlob, controller: FmuBlob) -> dict[str, Any]:
    spec, label, values, beta = t
    return {"label": label, **run_with_rows(spec, values, beta, plant, controller)}


def rerun_worst(spec: Spec, records: list[dict[str, Any]], wc: dict[str, Any] | None, values: list[list[float]],
                blobs: tuple[FmuBlob, FmuBlob], c: Any) -> list[dict[str, Any]]:
    """The worst runs (and the search's best) again, with rows, bound terms and hypotheses."""
    metric = spec.worst_case["metric"]
    todo = [(spec, f"sample {r['sample']}, beta = {r['beta']:g}", tuple(values[r["sample"]]), r["beta"])
            for r in worst_runs(records, metric, int(spec.analysis["worst"]))]
    if wc and wc.get("best"):
        b = wc["best"]
        todo.append((spec, f"worst case found (from sample {b['start_sample']}), beta = {b['beta']:g}",
                     tuple(b["values"]), b["beta"]))
    got: dict[str, dict[str, Any]] = {}
    engine.map_tasks(c, _rows_task, todo, blobs, lambda t: f"campaign-{spec.digest()[:12]}-rows-{t[1]}",
                     lambda t, res: got.__setitem__(t[1], res))
    return [got[t[1]] for t in todo]


def analysed(out: Path, spec: Spec) -> dict[str, Any] | None:
    """The summary of this campaign's finished analysis in OUT (summary.json, report.md), or None."""
    try:
        doc = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if doc.get("digest") != spec.digest() or "analysis_wall_s" not in doc or not (out / "report.md").is_file():
        return None
    return doc


def run(opts: Options) -> dict[str, Any]:
    """The whole campaign; its summary (also in OUT/summary.json). A campaign whose runs (and,
    when asked for, analysis) are all in OUT starts no cluster: its rerun only reads OUT."""
    t0 = time.perf_counter()
    spec = load(opts)
    blobs = (FmuBlob.of(opts.plant), FmuBlob.of(opts.controller))
    meta = {"digest": spec.digest(), "spec": spec.raw, "coupling": spec.coupling, "samples": spec.samples,
            "betas": spec.betas, "columns": spec.columns, "fmus": {"plant": blobs[0].sha256, "controller": blobs[1].sha256}}
    store.prepare(opts.out, meta)
    n_runs = spec.samples * len(spec.betas)
    where = opts.scheduler or f"a local Dask cluster of {opts.workers} worker(s)"
    tasks, skipped = pending(opts, spec)
    done_before = analysed(opts.out, spec)
    need_cluster = bool(tasks) or (opts.analyse and done_before is None)
    opts.log(f"campaign {spec.digest()[:12]}: {spec.samples} sample(s) x {len(spec.betas)} beta(s) = {n_runs} runs, "
             f"{spec.coupling} coupling, {'on ' + where if need_cluster else 'all in OUT, no cluster started'} "
             f"-> {opts.out}")
    with engine.client(opts.scheduler, opts.workers, opts.tls) if need_cluster else nullcontext(None) as c:
        ran = run_samples(opts, spec, blobs, c, tasks, skipped) if tasks else 0
        t_runs = time.perf_counter() - t0
        opts.log(f"runs: {ran} run now, {skipped} already on disk, {len(tasks)} task(s) sent ({t_runs:.1f} s)")
        values = spec.sample_values()
        records = store.write_samples(opts.out, spec.columns, values, spec.betas)
        summary: dict[str, Any] = {**(done_before or {}), "digest": spec.digest(), "spec": spec.raw,
                                   "coupling": spec.coupling, "runs": n_runs, "ran_now": ran, "skipped": skipped,
                                   "tasks_sent": len(tasks), "samples_wall_s": t_runs,
                                   "engine": opts.scheduler or f"LocalCluster({opts.workers})" if need_cluster else None,
                                   "fmi": {"plant": fmi_version(opts.plant),
                                           "controller": fmi_version(opts.controller)}}
        if opts.analyse and done_before is not None:
            opts.log("analysis: already in OUT (summary.json, report.md)")
        elif opts.analyse:
            t1 = time.perf_counter()
            wc = worst_case(opts, spec, records, blobs, c)
            t2 = time.perf_counter()
            worst = rerun_worst(spec, records, wc, values, blobs, c)
            t3 = time.perf_counter()
            from harness.campaign import report
            summary.update(report.write(opts.out, spec, records, worst, wc))
            summary["analysis_wall_s"] = {"worst_case_search": t2 - t1, "worst_runs": t3 - t2,
                                          "report": time.perf_counter() - t3}
            opts.log("analysis: worst-case search {:.1f} s, worst runs re-run {:.1f} s, figures and report {:.1f} s"
                     .format(*summary["analysis_wall_s"].values()))
    summary["wall_s"] = time.perf_counter() - t0
    atomic_write_text(opts.out / "summary.json", json.dumps(store.clean(summary), indent=1) + "\n")
    return summary


__all__ = ["METRICS", "Options", "run"]
