"""docs/ci.md's GitHub Actions workflow and GitLab CI job: their shell commands, extracted from the
page's YAML, run in a fresh clone of the repository, in order, each with bash -e as the runners
do; then the files their publishing steps name are there, and the JUnit file is valid.

To stay fast the jobs get what their variables allow: $SCENARIO a short scenario (the paper's, T =
0.3 s, beta = 10, one case) and $VENV a prepared virtual environment that sees the pinned
requirements of this test's own environment (through a .pth file), so `pip install -r
requirements.txt` finds them installed; everything else (the FMU build, the package install, the
run) is the page's commands as written. The clone is of the committed HEAD."""
from __future__ import annotations

import json
import os
import re
import site
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from junitparser import JUnitXml
from lxml import etree

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "ci.md"
SCHEMA = etree.XMLSchema(etree.parse(str(ROOT / "tests" / "data" / "junit-10.xsd")))


def yaml_blocks() -> list[dict]:
    return [yaml.safe_load(b) for b in re.findall(r"```yaml\n(.*?)```", PAGE.read_text(), re.S)]


def github_job() -> tuple[dict[str, str], list[str], list[dict]]:
    """(env, run commands, steps) of the workflow's one job."""
    wf = yaml_blocks()[0]
    (job,) = wf["jobs"].values()
    return dict(job.get("env", {})), [s["run"] for s in job["steps"] if "run" in s], job["steps"]


def gitlab_job() -> tuple[dict[str, str], list[str], dict]:
    (job,) = yaml_blocks()[1].values()
    return dict(job.get("variables", {})), list(job.get("before_script", [])) + list(job["script"]), job


def test_the_page_has_both_jobs():
    env, runs, steps = github_job()
    assert {"VENV", "SCENARIO"} <= set(env) and len(runs) >= 3
    assert any(s.get("uses", "").startswith("actions/checkout@") for s in steps)
    env, script, job = gitlab_job()
    assert {"VENV", "SCENARIO"} <= set(env) and job["artifacts"]["reports"]["junit"] == "results/junit.xml"


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A venv that sees the pinned requirements, and a short scenario file."""
    tmp = tmp_path_factory.mktemp("ci")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    purelib = subprocess.run([str(venv / "bin" / "python"), "-c",
                              "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    Path(purelib, "requirements.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    scen = json.loads((ROOT / "harness" / "scenarios" / "paper.json").read_text())
    scen.update(name="ci-short", T=0.3, betas=[10], cases=[c for c in scen["cases"] if c["name"] == "stated"])
    short = tmp / "short.json"
    short.write_text(json.dumps(scen))
    return tmp, venv, short


def run_job(tmp: Path, name: str, env_vars: dict[str, str], commands: list[str], venv: Path,
            scenario: Path) -> Path:
    clone = tmp / name
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update({k: str(v) for k, v in env_vars.items()})
    env.update(VENV=str(venv), SCENARIO=str(scenario), XDG_CACHE_HOME=str(tmp / f"{name}-cache"))
    for cmd in commands:
        r = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", cmd], cwd=clone, env=env, capture_output=True,
                           text=True, timeout=900)
        assert r.returncode == 0, f"{name}: {cmd}\n{r.stdout}\n{r.stderr}"
    return clone


def check_outputs(clone: Path, junit: str) -> None:
    path = clone / junit
    assert SCHEMA.validate(etree.parse(str(path))), SCHEMA.error_log
    xml = JUnitXml.fromfile(str(path))
    names = {c.name for s in xml for c in s}
    assert {"stated_beta10", "bound (40)", "Corollary 1"} <= names and xml.failures == 0
    assert (clone / "results" / "run" / "report.md").is_file()
    # the package was installed into $VENV, not run from the clone
    assert not (clone / "build" / "kernel").exists()


def test_the_github_workflow_runs_in_a_fresh_clone(prepared):
    tmp, venv, short = prepared
    env, runs, steps = github_job()
    clone = run_job(tmp, "github", env, runs, venv, short)
    published = [s["with"] for s in steps if s.get("uses", "").startswith("mikepenz/action-junit-report@")]
    artifacts = [s["with"]["path"] for s in steps if s.get("uses", "").startswith("actions/upload-artifact@")]
    assert published and artifacts
    check_outputs(clone, published[0]["report_paths"])
    assert all((clone / a).exists() for a in artifacts)


def test_the_gitlab_job_runs_in_a_fresh_clone(prepared):
    tmp, venv, short = prepared
    env, script, job = gitlab_job()
    clone = run_job(tmp, "gitlab", env, script, venv, short)
    check_outputs(clone, job["artifacts"]["reports"]["junit"])
    assert all((clone / p).exists() for p in job["artifacts"]["paths"])
