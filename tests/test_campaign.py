"""Robustness campaigns: bad specs, the sample set, the rows against single runs, resume after a
kill (only the missing runs sent, nothing rewritten; 20 random kills of the client, no run
simulated twice by the workers), an external Dask cluster (byte-identical, a worker killed
mid-campaign), a TLS cluster with certificates made here.

Small campaigns (a handful of samples, T = 0.05 s, no analysis unless tested); every process
started here is stopped in a finally; everything is on 127.0.0.1.
"""
from __future__ import annotations

import collections
import csv
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from processes import stop_all, wait_for_file

import figures
import markdown
from harness import cli
from harness.campaign import spec as spec_mod
from harness.campaign import store

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture(autouse=True, scope="module")
def kept_runs_here(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The workers of this module's campaigns keep their runs in a folder of their own."""
    ENV["HARNESS_RUN_CACHE"] = str(tmp_path_factory.mktemp("kept"))


def write_spec(folder: Path, samples: int = 4, T: float = 0.05, extra: str = "") -> Path:
    p = folder / "spec.toml"
    p.write_text(spec_mod.example(samples, T) + extra)
    return p


def campaign(spec: Path, out: Path, *args: str, timeout: float = 240,
             env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out), "--no-progress",
                           *args], cwd=ROOT, env=env or ENV, capture_output=True, text=True, timeout=timeout)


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
    """A row's metrics are those of `harness run` of that sample at that beta."""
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
    """SIGKILL of the campaign (and its local cluster) mid-run, then resume."""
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


def audited(tmp_path: Path, name: str) -> tuple[dict[str, str], Path]:
    """An environment whose workers keep their runs in tmp_path and journal every run they simulate."""
    journal = tmp_path / f"{name}.journal"
    return {**ENV, "HARNESS_RUN_CACHE": str(tmp_path / f"{name}.kept"), "HARNESS_CAMPAIGN_JOURNAL": str(journal)}, journal


def simulated(journal: Path) -> collections.Counter:
    """(sample, beta) -> how many times a worker simulated it (the workers' own count)."""
    lines = journal.read_text().splitlines() if journal.is_file() else []
    return collections.Counter((int(ln.split()[1]), float(ln.split()[2])) for ln in lines)


def stats(folder: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted(folder.glob("*.json"))}


def test_a_resume_sends_only_the_missing_runs_and_a_finished_campaign_nothing(reference, tmp_path):
    """A rerun of a finished campaign (the same command, or --resume) sends 0 tasks, starts no
    cluster and touches no file of OUT; with 3 runs removed it simulates exactly those 3 (the
    workers' journal), in 2 tasks, and leaves the 5 others' files as they were."""
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    spec = write_spec(tmp_path)
    env, journal = audited(tmp_path, "w")
    before, csv_before = stats(out / "runs"), (out / "samples.csv").stat()
    for extra in ((), ("--resume",)):
        r = campaign(spec, out, "--no-analysis", "--workers", "2", *extra, env=env)
        assert r.returncode == 0, r.stderr
        assert "0 run now, 8 already on disk, 0 task(s) sent" in r.stdout and "no cluster started" in r.stdout, r.stdout
    assert stats(out / "runs") == before
    assert (out / "samples.csv").stat().st_ino == csv_before.st_ino
    assert (out / "samples.csv").stat().st_mtime_ns == csv_before.st_mtime_ns
    assert not simulated(journal)
    gone = [store.run_file(out, 0, 1), store.run_file(out, 2, 0), store.run_file(out, 2, 1)]
    for p in gone:
        p.unlink()
    r = campaign(spec, out, "--no-analysis", "--workers", "2", env=env)
    assert r.returncode == 0, r.stderr
    assert "3 run now, 5 already on disk, 2 task(s) sent" in r.stdout, r.stdout
    assert simulated(journal) == {(0, 10.0): 1, (2, 2.0): 1, (2, 10.0): 1}
    after = stats(out / "runs")
    names = {p.name for p in gone}
    assert {k: v for k, v in after.items() if k not in names} == {k: v for k, v in before.items() if k not in names}
    assert set(after) == set(before)
    assert (out / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()


def test_a_kept_run_that_is_not_whole_is_computed_again(tmp_path, monkeypatch):
    """A worker keeps its runs without fsync (a crash of the machine may leave a kept file empty
    or cut): such a file, or one holding another run's record, is computed again, to the same
    record; a whole one is taken as it is."""
    from harness.campaign import run as crun, worker
    from harness.system.paths import DEFAULT_CONTROLLER, DEFAULT_PLANT
    monkeypatch.setenv("HARNESS_RUN_CACHE", str(tmp_path / "kept"))
    journal = tmp_path / "journal"
    monkeypatch.setenv("HARNESS_CAMPAIGN_JOURNAL", str(journal))
    spec = crun.load(crun.Options(spec=str(write_spec(tmp_path, samples=2)), out=tmp_path / "out",
                                  plant=str(DEFAULT_PLANT), controller=str(DEFAULT_CONTROLLER), workers=1))
    plant, controller = worker.FmuBlob.of(DEFAULT_PLANT), worker.FmuBlob.of(DEFAULT_CONTROLLER)
    task = worker.Task(0, tuple(spec.sample_values()[0]), (2.0,), spec, False, False)
    first = worker.run_sample(task, plant, controller)
    kept = worker.kept_runs(worker.campaign_key(spec, plant, controller)) / "s0000000_beta2.0.json"
    whole = kept.read_text()
    assert first[0]["status"] == "ok" and json.loads(whole) == first[0]
    other = json.dumps({**first[0], "beta": 10.0}) + "\n"
    for broken in ("", whole[:len(whole) // 2], other):
        kept.write_text(broken)
        assert worker.run_sample(task, plant, controller) == first
        assert kept.read_text() == whole
    assert worker.run_sample(task, plant, controller) == first
    assert len(journal.read_text().splitlines()) == 4   # the first run and the three broken ones
    # several samples in one Dask task: each sample's records, in order (the kept one read back)
    other_task = worker.Task(1, tuple(spec.sample_values()[1]), (2.0, 10.0), spec, False, False)
    both = worker.run_samples_of((task, other_task), plant, controller)
    assert both[0] == first and [r["beta"] for r in both[1]] == [2.0, 10.0]
    assert both[1] == worker.run_sample(other_task, plant, controller)
    assert len(journal.read_text().splitlines()) == 6


def test_a_large_campaign_sends_several_samples_in_a_task_and_each_worker_thread_many_tasks():
    """batch_size: up to MAX_BATCH samples in one Dask task (the scheduler's work per task
    shared), one for a small campaign, and never so many that a worker thread gets fewer than
    BATCHES_PER_THREAD tasks (the workers then finish together)."""
    import math
    from harness.campaign import run as crun
    assert crun.batch_size(1000, 2) == crun.MAX_BATCH > 1
    assert crun.batch_size(4, 2) == crun.batch_size(0, 2) == crun.batch_size(5, 0) == 1
    for n in (1, 7, 16, 40, 100, 333, 1000, 10**5):
        for threads in (1, 2, 3, 8, 64):
            size = crun.batch_size(n, threads)
            assert 1 <= size <= crun.MAX_BATCH
            assert math.ceil(n / size) >= min(n, crun.BATCHES_PER_THREAD * threads)


def test_twenty_client_kills_lose_nothing_and_compute_no_run_twice(tmp_path):
    """SIGKILL of the campaign's client at 20 random moments (during its start, after a few runs
    are on disk, or just as a worker has finished a run the client has not yet written), a
    resume after each: samples.csv byte-identical to an uninterrupted campaign, and each run
    simulated exactly once over the whole sequence (the workers' journal)."""
    seed = int(os.environ.get("CAMPAIGN_KILL_SEED") or random.randrange(1 << 30))   # a failure names it
    rng = random.Random(seed)
    samples = 40
    # runs of about 1 s of simulated time: a worker that dies with its client is then almost never
    # between keeping a run and journalling it (that window is microseconds, a run milliseconds)
    spec = write_spec(tmp_path, samples=samples, T=1.0)
    ref_env, _ = audited(tmp_path, "ref")
    r = campaign(spec, tmp_path / "ref", "--no-analysis", "--workers", "2", env=ref_env)
    assert r.returncode == 0, r.stderr
    env, journal = audited(tmp_path, "w")
    out = tmp_path / "out"
    kept = Path(env["HARNESS_RUN_CACHE"])
    kills, moments, groups = 0, [], []
    try:
        while kills < 20:
            have = len(store.finished(out)) if (out / "runs").is_dir() else 0
            proc = subprocess.Popen([sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out),
                                     "--no-analysis", "--workers", "2", "--no-progress"], cwd=ROOT, env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            groups.append(proc.pid)
            mode = rng.choice(("start", "runs", "kept"))
            t0 = time.monotonic()
            if mode == "start":        # anywhere in its start (imports, spec, cluster) up to its first run
                deadline = t0 + rng.uniform(0.0, 2.0)
                while time.monotonic() < deadline and (not (out / "runs").is_dir()
                                                       or len(store.finished(out)) == have):
                    time.sleep(0.002)
            elif mode == "runs":       # a few runs after this attempt's first, then a moment more
                n = have + rng.randint(1, 3)
                while proc.poll() is None and len(store.finished(out)) < n and time.monotonic() - t0 < 60:
                    time.sleep(0.002)
                time.sleep(rng.uniform(0.0, 0.02))
            else:                      # a run finished on a worker and not yet in OUT
                while proc.poll() is None and time.monotonic() - t0 < 60:
                    done = len(store.finished(out)) if (out / "runs").is_dir() else 0
                    if len(list(kept.glob("*/*.json"))) > done:
                        break
                    time.sleep(0.001)
            if proc.poll() is not None:
                assert proc.returncode == 0, f"seed {seed}: the campaign failed ({mode})"
                break          # finished before the kill: not counted
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            kills += 1
            moments.append(f"{mode} {time.monotonic() - t0:.2f} s, {have} runs on disk before")
        assert kills == 20, f"seed {seed}: the campaign finished after {kills} kills: make it longer"
        r = campaign(spec, out, "--no-analysis", "--workers", "2", env=env)
        assert r.returncode == 0, r.stderr
        for pgid in groups:   # a killed client's workers end with it (their parent's pipe closes)
            t0 = time.monotonic()
            while not group_gone(pgid):
                assert time.monotonic() - t0 < 20, f"a worker of killed client {pgid} survived it"
                time.sleep(0.05)
    finally:
        for pgid in groups:
            if not group_gone(pgid):
                os.killpg(pgid, signal.SIGKILL)
    history = f"seed {seed}; kills: " + "; ".join(moments)
    assert (out / "samples.csv").read_bytes() == (tmp_path / "ref" / "samples.csv").read_bytes(), history
    counts = simulated(journal)
    assert sorted(counts) == [(i, b) for i in range(samples) for b in (2.0, 10.0)], history
    assert max(counts.values()) == 1, f"computed twice: {[k for k, v in counts.items() if v > 1]}; {history}"
    assert not list(kept.glob("*/*.json")), "the kept runs outlived the finished campaign"


def group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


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
        wait_for_file(sfile, "the scheduler")
        workers = [start("worker", "--scheduler-file", str(sfile), "--nworkers", "1", "--nthreads", "1",
                         "--no-nanny", "--host", "127.0.0.1", "--no-dashboard") for _ in range(2)]
        from distributed import Client
        with Client(scheduler_file=str(sfile), timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield sfile, workers
    finally:
        stop_all(procs)


def test_external_cluster_byte_identical_and_a_killed_worker_loses_nothing(reference, dask_cluster, tmp_path):
    """The same campaign on `dask scheduler` + 2 `dask worker`; one worker killed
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


def test_a_campaign_and_a_runs_results_never_overwrite_each_other(reference, tmp_path, capsys):
    """-o of a campaign on a run's results folder, a run or check/report on a campaign's folder:
    one line, exit 2, nothing written."""
    run_dir = tmp_path / "paper"
    assert cli.main(["paper", "--T", "0.003", "--betas", "2", "--cases", "zero", "--no-check", "--no-progress",
                     "-o", str(run_dir)]) == 0
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    capsys.readouterr()
    assert cli.main(["campaign", str(write_spec(tmp_path)), "-o", str(run_dir), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a campaign would overwrite" in err
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before
    meta = (reference / "campaign.json").read_bytes()
    for argv in (["check", str(reference)], ["report", str(reference)],
                 ["paper", "--T", "0.003", "--no-check", "--no-progress", "-o", str(reference)]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "a campaign folder" in err, argv
    assert (reference / "campaign.json").read_bytes() == meta and not list(reference.glob("*_beta*.csv"))


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def certificates(folder: Path) -> dict[str, Path]:
    """A CA made here, and a certificate it signs for each of: the scheduler and worker (one),
    the client; PEM files."""
    folder.mkdir()
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
            "-subj", "/CN=test campaign CA", cwd=folder)
    for who in ("cluster", "client"):
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{who}.key", "-out", f"{who}.csr",
                "-subj", f"/CN={who}", cwd=folder)
        (folder / f"{who}.ext").write_text("subjectAltName = IP:127.0.0.1, DNS:localhost\n")
        openssl("x509", "-req", "-in", f"{who}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                "-out", f"{who}.pem", "-days", "2", "-extfile", f"{who}.ext", cwd=folder)
    return {n: folder / n for n in ("ca.pem", "cluster.pem", "cluster.key", "client.pem", "client.key")}


@pytest.fixture
def tls_cluster(tmp_path):
    """`dask scheduler --protocol tls` and two `dask worker` on 127.0.0.1, certificates made here."""
    pem = certificates(tmp_path / "pki")
    tls = ["--tls-ca-file", str(pem["ca.pem"]), "--tls-cert", str(pem["cluster.pem"]),
           "--tls-key", str(pem["cluster.key"])]
    sfile = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(*cmd: str) -> None:
        procs.append(subprocess.Popen([str(BIN / "dask"), *cmd], cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, start_new_session=True))

    try:
        start("scheduler", "--protocol", "tls", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
              "--scheduler-file", str(sfile), *tls)
        wait_for_file(sfile, "the TLS scheduler")
        address = json.loads(sfile.read_text())["address"]
        assert address.startswith("tls://127.0.0.1:"), address
        for _ in range(2):
            start("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-nanny", "--host", "127.0.0.1",
                  "--no-dashboard", *tls)
        from distributed import Client
        from distributed.security import Security
        sec = Security(tls_ca_file=str(pem["ca.pem"]), tls_client_cert=str(pem["client.pem"]),
                       tls_client_key=str(pem["client.key"]), require_encryption=True)
        with Client(address, security=sec, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield address, pem
    finally:
        stop_all(procs)


def test_a_tls_cluster_gives_the_local_samples_csv_and_refuses_a_client_without_certificates(
        reference, tls_cluster, tmp_path):
    address, pem = tls_cluster
    spec = write_spec(tmp_path)
    env = {**ENV, "HARNESS_RUN_CACHE": str(tmp_path / "kept")}
    r = campaign(spec, tmp_path / "tls", "--no-analysis", "--scheduler", address, "--tls-ca-file", str(pem["ca.pem"]),
                 "--tls-cert", str(pem["client.pem"]), "--tls-key", str(pem["client.key"]), env=env)
    assert r.returncode == 0, r.stderr
    assert f"on {address}" in r.stdout and "8 run now" in r.stdout, r.stdout
    assert (tmp_path / "tls" / "samples.csv").read_bytes() == (reference / "samples.csv").read_bytes()
    # no certificate: refused before anything is sent; a certificate of another CA: no connection
    r = campaign(spec, tmp_path / "none", "--no-analysis", "--scheduler", address, env=env)
    assert r.returncode == 2 and "needs --tls-ca-file and --tls-cert" in r.stderr, r.stderr
    other = certificates(tmp_path / "other-pki")
    r = campaign(spec, tmp_path / "other", "--no-analysis", "--scheduler", address, "--tls-ca-file",
                 str(other["ca.pem"]), "--tls-cert", str(other["client.pem"]), "--tls-key", str(other["client.key"]),
                 env={**env, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "3s"}, timeout=120)
    assert r.returncode == 2 and "cannot connect" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not list((tmp_path / "other" / "runs").glob("*.json"))
    # the address as plain tcp: refused with certificates, and the TLS port speaks no plain tcp
    r = campaign(spec, tmp_path / "tcp", "--no-analysis", "--scheduler", address.replace("tls://", "tcp://"),
                 "--tls-ca-file", str(pem["ca.pem"]), "--tls-cert", str(pem["client.pem"]), env=env)
    assert r.returncode == 2 and "the address is tls://" in r.stderr, r.stderr


# ------------------------------------------------------------------------------- the analysis

def test_analysis_writes_the_report_figures_and_the_worst_case(tmp_path):
    spec = write_spec(tmp_path, samples=3, extra="[analysis]\nworst = 1\nbound = true\n"
                                                 "[worst_case]\nstarts = 1\nmax_evals = 4\n")
    out = tmp_path / "out"
    with socket.socket() as taken:   # Dask's default HTTP port in use (a notebook's cluster): no warning
        try:
            taken.bind(("127.0.0.1", 8787))
            taken.listen()
        except OSError:
            pass   # (in use already)
        r = campaign(spec, out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "already in use" not in r.stderr and "warn" not in r.stderr.lower(), r.stderr
    for f in ("report.md", "summary.json", "worst_case.json", "histograms.svg", "metrics_vs_parameters.svg",
              "worst_runs.svg"):
        assert (out / f).is_file(), f
    got = rows(out)
    assert all(r["bound_ok"] in ("true", "false") and float(r["delta"]) >= 0 for r in got)
    wc = json.loads((out / "worst_case.json").read_text())["best"]
    start = max(float(r[wc["metric"]]) for r in got if float(r["beta"]) == wc["beta"])
    assert wc["value"] >= start  # the search starts from the worst sample and keeps the best
    markdown.assert_tables_well_formed((out / "report.md").read_text(), at_least=2)
    # figures: overlaps mix no colours (step outlines, hollow markers), the legend says which is which
    for f in ("histograms.svg", "metrics_vs_parameters.svg", "worst_runs.svg"):
        doc = (out / f).read_text()
        figures.assert_every_line_visible(doc)
        assert "fill-opacity" not in doc.replace('fill-opacity="0.8" stroke="#cccccc"', ""), f   # (legend frames)
    hist = (out / "histograms.svg").read_text()
    assert "beta = 2 (solid outline)" in hist and "beta = 10 (dashed outline)" in hist
    assert "beta = 10 (squares)" in (out / "metrics_vs_parameters.svg").read_text()
    assert 'class="left-edge"' in (out / "worst_runs.svg").read_text()   # t = 0 on the log time axis
    assert "the worst runs by ||q_tilde(T)|| (and the worst case found)" in (out / "worst_runs.svg").read_text()
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 6 and s["worst_runs"][0]["status"] == "ok" and "thm2_default" in s["worst_runs"][0]
    # a rerun of the finished campaign reads OUT: no cluster, the analysis's files as they were
    before = {f: (out / f).stat().st_mtime_ns for f in ("report.md", "worst_case.json", "histograms.svg")}
    r = campaign(spec, out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "no cluster started" in r.stdout and "analysis: already in OUT" in r.stdout, r.stdout
    assert {f: (out / f).stat().st_mtime_ns for f in before} == before
    assert json.loads((out / "summary.json").read_text())["worst_runs"] == s["worst_runs"]


WORST_SPEC = """base = "paper"
samples = 8
seed = 7
method = "sobol"
betas = [10]
T = 2.0
[plant]
m_e = { uniform = [1.0, 3.0] }
[case]
q_tilde0_deg = { uniform = [[-5, -5], [5, 5]] }
[analysis]
worst = 1
[worst_case]
starts = 1
max_evals = 8
"""


def test_the_default_worst_case_search_looks_past_the_initial_error(tmp_path):
    """On a box where the largest initial error is not the largest error at T (beta = 10 has
    forgotten q_tilde(0) by T = 2 s), the default search maximises ||q_tilde(T)||: it starts from
    the sample worst at T and ends at least as bad as every sample. Maximising max ||q_tilde||
    (= ||q_tilde(0)|| here) it started from the largest initial error and climbed to a larger one."""
    spec = tmp_path / "spec.toml"
    spec.write_text(WORST_SPEC)
    out = tmp_path / "out"
    r = campaign(spec, out, "--workers", "2")
    assert r.returncode == 0, r.stderr
    got = rows(out)
    by_q0 = max(got, key=lambda r: float(r["max_q_tilde_deg"]))     # the largest initial error
    by_T = max(got, key=lambda r: float(r["q_tilde_T_deg"]))
    assert by_q0["sample"] != by_T["sample"], "the spec no longer separates the two objectives"
    doc = json.loads((out / "worst_case.json").read_text())
    assert doc["metric"] == "q_tilde_T_deg"
    best = doc["best"]
    assert best["start_sample"] == int(by_T["sample"])
    assert best["record"]["q_tilde_T_deg"] >= float(by_T["q_tilde_T_deg"]) > float(by_q0["q_tilde_T_deg"])
    rep = (out / "report.md").read_text()
    assert "maximising ||q_tilde(T)|| (`q_tilde_T_deg`" in rep and "by ||q_tilde(T)||" in rep
    markdown.assert_tables_well_formed(rep, at_least=2)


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
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0",
                      scheduler_kwargs={"dashboard": False}) as cl, \
            Client(cl) as c:
        def on_result(t: int, r: int) -> None:
            if not got:  # the first result in: the scheduler gives up a task still to come
                c.cancel([Future(f"t-{5 if t != 5 else 4}", client=c)], force=True)
            got.append((t, r))
        keys = []
        engine.map_tasks(c, _twice, list(range(6)), (100,), lambda t: keys.append(t) or f"t-{t}", on_result)
    assert sorted(got) == [(t, 2 * t + 100) for t in range(6)]
    assert len(keys) == 7   # six tasks and one submitted again
