"""Robustness campaigns (issue 14): bad specs, the sample set, the rows against single runs,
resume after a kill, an external Dask cluster (byte-identical, a worker killed mid-campaign).

Small campaigns (a handful of samples, T = 0.05 s, no analysis unless tested); every process
started here is stopped in a finally; everything is on 127.0.0.1.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness import cli
from harness.campaign import spec as spec_mod
from harness.campaign import store

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def write_spec(folder: Path, samples: int = 4, T: float = 0.05, extra: str = "") -> Path:
    p = folder / "spec.toml"
    p.write_text(spec_mod.example(samples, T) + extra)
    return p


def campaign(spec: Path, out: Path, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out), "--no-progress",
                           *args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)


def rows(out: Path) -> list[dict[str, str]]:
    with open(out / "samples.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted local-cluster campaign of 4 samples x 2 betas, no analysis."""
    d = tmp_path_factory.mktemp("ref")
    r = campaign(write_spec(d), d / "out", "--workers", "2", "--no-analysis")
    assert r.returncode == 0, r.stderr
    return d / "out"


# ------------------------------------------------------------------------------- bad specs: exit 2

@pytest.mark.parametrize("extra, words", [
    ("[controller]\nno_such = { uniform = [1, 2] }\n", "no such parameter"),
    ("", "outside the FMU's allowed range"),
])
def test_a_bad_spec_is_one_line_and_exit_2(tmp_path, capsys, extra, words):
    text = spec_mod.example(3, 0.05) + extra
    if not extra:
        text = text.replace("m_e = { uniform = [1.0, 3.0] }", "m_e = { uniform = [-1.0, 3.0] }")
    (tmp_path / "s.toml").write_text(text)
    assert cli.main(["campaign", str(tmp_path / "s.toml"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err
    assert not (tmp_path / "out").exists()  # nothing ran, nothing written


def test_negative_samples_and_unknown_plant_parameter(tmp_path, capsys):
    (tmp_path / "a.toml").write_text(spec_mod.example(-3, 0.05))
    assert cli.main(["campaign", str(tmp_path / "a.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "samples: must be >= 1" in capsys.readouterr().err
    (tmp_path / "b.toml").write_text(spec_mod.example(3, 0.05) + "[plant.mass]\nuniform = [1, 2]\n")
    assert cli.main(["campaign", str(tmp_path / "b.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "plant.mass: the plant FMU has no such parameter" in capsys.readouterr().err


def test_the_sample_set_is_a_pure_function_of_spec_and_seed(tmp_path):
    params = {"plant": {"m_e": {"start": 3.0, "min": 0.0, "max": 1e6}, "R[1]": {"start": 2.4, "min": 0.0, "max": 1e6}},
              "controller": {}}
    raw = {"samples": 16, "seed": 7, "method": "sobol", "betas": [2],
           "plant": {"m_e": {"uniform": [1.0, 3.0]}, "R[1]": {"relative": 0.2}}}
    for method in spec_mod.METHODS:
        a = spec_mod.parse({**raw, "method": method}, "s", None, params)
        b = spec_mod.parse({**raw, "method": method}, "s", None, params)
        c = spec_mod.parse({**raw, "method": method, "seed": 8}, "s", None, params)
        assert a.sample_values() == b.sample_values() != c.sample_values()
        assert a.digest() == b.digest() != c.digest()
        v = a.sample_values()
        assert all(1.0 <= x[0] <= 3.0 and 1.92 <= x[1] <= 2.88 for x in v)


# ------------------------------------------------------------------------- runs equal single runs

def test_rows_equal_single_harness_runs(reference, tmp_path):
    """Acceptance 4: a row's metrics are those of `harness run` of that sample at that beta."""
    got = rows(reference)
    assert [(int(r["sample"]), float(r["beta"])) for r in got] == [(i, b) for i in range(4) for b in (2.0, 10.0)]
    for r in (got[1], got[6]):
        scen = {"T": 0.05, "betas": [float(r["beta"])], "step": {"coupling": "newton"},
                "plant": {"m_e": float(r["plant.m_e"]), "R[1]": float(r["plant.R[1]"])},
                "cases": [{"name": "one", "q_tilde0_deg": [float(r["case.q_tilde0_deg[1]"]),
                                                           float(r["case.q_tilde0_deg[2]"])]}]}
        (tmp_path / "one.json").write_text(json.dumps(scen))
        assert cli.main(["run", str(tmp_path / "one.json"), "-o", str(tmp_path / "one"), "--no-check", "-j", "1",
                         "--no-progress"]) == 0
        ex = json.loads((tmp_path / "one" / "summary.json").read_text())["cases"][0]
        s = ex["extrema"]
        assert r["status"] == "ok"
        assert float(r["max_q_tilde_deg"]) == s["max_q_tilde_norm_deg"]
        assert float(r["q_tilde_T_deg"]) == s["q_tilde_norm_T_deg"]
        assert float(r["peak_u_P_V"]) == max(s["peak_abs_u_P"])
        assert float(r["peak_I_P_A"]) == max(s["peak_abs_I_P"])
        assert int(r["count.plant_steps"]) == ex["counts"]["plant_steps"]


def test_another_spec_on_the_same_out_is_refused_and_the_same_one_skips_everything(reference, tmp_path):
    r = campaign(write_spec(tmp_path, samples=5), reference, "--no-analysis")
    assert r.returncode == 2 and "holds another campaign" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    before = (reference / "samples.csv").read_bytes()
    spec = write_spec(tmp_path)
    r = campaign(spec, reference, "--no-analysis", "--resume", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "0 run now, 8 already on disk" in r.stdout
    assert (reference / "samples.csv").read_bytes() == before


# --------------------------------------------------------------------------------- kill, resume

def wait_for_runs(out: Path, n: int, proc: subprocess.Popen, timeout: float = 180) -> None:
    t0 = time.monotonic()
    while len(store.finished(out)) < n:
        assert proc.poll() is None, "the campaign ended before it could be killed"
        assert time.monotonic() - t0 < timeout, "no runs appeared"
        time.sleep(0.005)   # runs take a few ms each: a coarse poll can miss the window to kill in


def test_killed_campaign_resumes_to_the_same_samples_csv(reference, tmp_path):
    """Acceptance 3: SIGKILL of the campaign (and its local cluster) mid-run, then resume."""
    spec = write_spec(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out), "--no-analysis",
                             "--workers", "1", "--no-progress"], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for_runs(out, 2, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    done = len(store.finished(out))
    assert 2 <= done < 8 and not (out / "samples.csv").exists()
    r = campaign(spec, out, "--no-analysis", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert f"{8 - done} run now, {done} already on disk" in r.stdout
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


# ----------------------------------------------------------------------- an external Dask cluster

@pytest.fixture
def dask_cluster(tmp_path):
    """A `dask scheduler` and two `dask worker` processes (no nanny) on 127.0.0.1."""
    sfile = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(*cmd: str) -> subprocess.Popen:
        p = subprocess.Popen([str(BIN / "dask"), *cmd], cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        procs.append(p)
        return p

    try:
        start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sfile))
        t0 = time.monotonic()
        while not sfile.is_file():
            assert time.monotonic() - t0 < 60, "the scheduler did not start"
            time.sleep(0.1)
        workers = [start("worker", "--scheduler-file", str(sfile), "--nworkers", "1", "--nthreads", "1",
                         "--no-nanny", "--host", "127.0.0.1", "--no-dashboard") for _ in range(2)]
        from distributed import Client
        with Client(scheduler_file=str(sfile), timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield sfile, workers
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


def test_external_cluster_byte_identical_and_a_killed_worker_loses_nothing(reference, dask_cluster, tmp_path):
    """Acceptance 2: the same campaign on `dask scheduler` + 2 `dask worker`; one worker killed
    after the first runs: every run is there exactly once, samples.csv byte-identical."""
    sfile, workers = dask_cluster
    spec = write_spec(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out), "--no-analysis",
                             "--scheduler", str(sfile), "--no-progress"], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for_runs(out, 1, proc)
        workers[0].kill()
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    assert proc.returncode == 0, stderr
    assert workers[0].poll() is not None
    got = rows(out)
    keys = [(r["sample"], r["beta"]) for r in got]
    assert len(keys) == len(set(keys)) == 8
    assert len(list((out / "runs").glob("*.json"))) == 8
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


# ------------------------------------------------------------------------------- the analysis

def test_analysis_writes_the_report_figures_and_the_worst_case(tmp_path):
    spec = write_spec(tmp_path, samples=3, extra="[analysis]\nworst = 1\nbound = true\n"
                                                 "[worst_case]\nstarts = 1\nmax_evals = 4\n")
    out = tmp_path / "out"
    r = campaign(spec, out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    for f in ("report.md", "summary.json", "worst_case.json", "histograms.svg", "metrics_vs_parameters.svg",
              "worst_runs.svg"):
        assert (out / f).is_file(), f
    got = rows(out)
    assert all(r["bound_ok"] in ("true", "false") and float(r["delta"]) >= 0 for r in got)
    wc = json.loads((out / "worst_case.json").read_text())["best"]
    start = max(float(r["max_q_tilde_deg"]) for r in got if float(r["beta"]) == wc["beta"])
    assert wc["value"] >= start  # the search starts from the worst sample and keeps the best
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 6 and s["worst_runs"][0]["status"] == "ok" and "thm2_default" in s["worst_runs"][0]


def _twice(x: int, shared: int) -> int:
    time.sleep(0.1)  # the last tasks are still to come when the first result is in
    return 2 * x + shared


def test_a_task_the_scheduler_gives_up_is_submitted_again_and_reported_once():
    """engine.map_tasks: a task whose future is cancelled under it (what the scheduler did to a
    killed worker's finished task: "already forgotten") runs again under a new key; every task's
    result reaches on_result exactly once."""
    from distributed import Client, Future, LocalCluster
    from harness.campaign import engine
    got: list[tuple[int, int]] = []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cl, \
            Client(cl) as c:
        def on_result(t: int, r: int) -> None:
            if not got:  # the first result in: the scheduler gives up a task still to come
                c.cancel([Future(f"t-{5 if t != 5 else 4}", client=c)], force=True)
            got.append((t, r))
        keys = []
        engine.map_tasks(c, _twice, list(range(6)), (100,), lambda t: keys.append(t) or f"t-{t}", on_result)
    assert sorted(got) == [(t, 2 * t + 100) for t in range(6)]
    assert len(keys) == 7   # six tasks and one submitted again
