"""The installable package (pyproject.toml): `pip install .` of a copy of the repository into a
fresh venv, the copy then deleted; `rled-harness paper` runs from another folder with the FMUs the
wheel carries; a separately started `dask scheduler` and `dask worker` of that venv, with no
PYTHONPATH and no repository anywhere on disk, run a campaign's tasks.

The fresh venv sees the packages of this test's own environment through a .pth file (the pinned
requirements, installed once), and installs this project alone into its own site-packages
(--no-deps --no-build-isolation: setuptools comes from the pinned requirements, nothing is
downloaded). Every process started here runs on 127.0.0.1 and is stopped in a finally.
"""
from __future__ import annotations

import csv
import os
import shutil
import site
import subprocess
import sys
import time
from pathlib import Path

import pytest

from processes import stop_all, wait_for_file

ROOT = Path(__file__).resolve().parents[1]


def tracked_files() -> list[str]:
    r = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    return [f for f in r.stdout.decode().split("\0") if f]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv python, its environment, a work folder): the project installed from a copy that is
    deleted afterwards."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    for f in tracked_files():
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    (src / "dist").mkdir()
    for fmu in sorted((ROOT / "dist").glob("*.fmu")):  # what ./build.sh leaves in a clone
        shutil.copy2(fmu, src / "dist" / fmu.name)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    own = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True).stdout.strip()
    Path(own, "requirements.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["XDG_CACHE_HOME"] = str(tmp / "cache")
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                        "--disable-pip-version-check", "-q", str(src)], cwd=tmp, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    shutil.rmtree(src)
    work = tmp / "work"
    work.mkdir()
    return py, env, work


def test_the_package_is_installed_with_its_console_script_and_fmus(installed):
    py, env, work = installed
    r = subprocess.run([str(py), "-c", "import harness, fmu_src.model.rled; from harness.system import paths; "
                        "print(harness.__file__); print(paths.DIST); print(paths.IN_CLONE)"],
                       cwd=work, env=env, capture_output=True, text=True, check=True)
    where, dist, in_clone = r.stdout.split("\n")[:3]
    venv = py.parent.parent
    assert where.startswith(str(venv)) and dist.startswith(str(venv)) and in_clone == "False"
    assert sorted(p.name for p in Path(dist).glob("*.fmu")) == sorted(p.name for p in (ROOT / "dist").glob("*.fmu"))
    assert (venv / "bin" / "rled-harness").is_file()


def test_rled_harness_paper_runs_from_another_folder(installed):
    py, env, work = installed
    r = subprocess.run([str(py.parent / "rled-harness"), "paper", "--T", "0.3", "--betas", "10", "--cases", "stated",
                        "--no-progress", "-o", "out"], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (work / "out" / "report.md").is_file() and (work / "out" / "checks.json").is_file()
    assert "6 of 7 checks pass" in r.stdout
    # the compiled loop was built on first use, into the user's cache (the package has no build/)
    assert (Path(env["XDG_CACHE_HOME"]) / "rled-fmu" / "kernel" / "libfastloop.so").is_file()


def test_a_dask_worker_of_the_venv_runs_campaign_tasks_without_pythonpath(installed):
    py, env, work = installed
    sfile = work / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(*cmd: str) -> subprocess.Popen:
        p = subprocess.Popen([str(py), "-m", "dask", *cmd], cwd=work, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        procs.append(p)
        return p

    spec = work / "spec.toml"
    r = subprocess.run([str(py), "-c", "from harness.campaign import spec; print(spec.example(2, 0.05), end='')"],
                       cwd=work, env=env, capture_output=True, text=True, check=True)
    spec.write_text(r.stdout)
    try:
        start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", str(sfile))
        wait_for_file(sfile, "the scheduler")
        start("worker", "--scheduler-file", str(sfile), "--nworkers", "1", "--nthreads", "1", "--no-nanny",
              "--host", "127.0.0.1", "--no-dashboard")
        r = subprocess.run([str(py.parent / "rled-harness"), "campaign", str(spec), "-o", "camp", "--scheduler",
                            str(sfile), "--no-analysis", "--no-progress"], cwd=work, env=env, capture_output=True,
                           text=True, timeout=300)
    finally:
        stop_all(procs)
    assert r.returncode == 0, r.stdout + r.stderr
    with open(work / "camp" / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and all(row["status"] == "ok" for row in rows), rows
