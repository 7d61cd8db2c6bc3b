"""--junit FILE and the verdict words: the JUnit XML of run/paper/check/campaign read back by
junitparser and validated against Jenkins' JUnit schema (tests/data/junit-10.xsd); a failing check
is exactly that testcase's <failure>; Ctrl-C still leaves a valid file; every printed FAIL (console,
report.md, checks.json, JUnit) goes with a non-zero exit status, and a row that does not decide it
reads NOT GUARANTEED.

Short runs: beta = 10, the `stated` case, T = 0.3 s passes every observed check (Theorem 2's
hypotheses fail for the paper's gains); T = 0.05 s is too short for Corollary 1, which fails.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from junitparser import Error, Failure, JUnitXml
from lxml import etree

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = etree.XMLSchema(etree.parse(str(ROOT / "tests" / "data" / "junit-10.xsd")))
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SHORT = ["--betas", "10", "--cases", "stated", "--no-progress", "-j", "2"]
HYP = "Theorem 2 hypotheses (35)-(38)"


def harness(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness", *argv], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def valid(path: Path) -> JUnitXml:
    """The file validates against the schema and parses with junitparser."""
    doc = etree.parse(str(path))
    assert SCHEMA.validate(doc), SCHEMA.error_log
    return JUnitXml.fromfile(str(path))


def cases(xml: JUnitXml) -> dict[str, object]:
    return {f"{c.classname}/{c.name}": c for suite in xml for c in suite}


def failures(xml: JUnitXml) -> list[str]:
    return sorted(f"{c.classname}/{c.name}" for suite in xml for c in suite
                  if any(isinstance(r, Failure) for r in c.result))


@pytest.fixture(scope="module")
def passing(tmp_path_factory):
    """A run whose observed checks all pass (exit 0), with its JUnit file and console."""
    d = tmp_path_factory.mktemp("pass")
    r = harness("paper", "--T", "0.3", *SHORT, "-o", str(d / "out"), "--junit", str(d / "run.xml"))
    return d, r


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """A run in which Corollary 1 fails (exit 1)."""
    d = tmp_path_factory.mktemp("fail")
    r = harness("paper", "--T", "0.05", *SHORT, "-o", str(d / "out"), "--junit", str(d / "run.xml"))
    return d, r


def test_a_passing_run_has_no_failure_and_the_hypotheses_read_not_guaranteed(passing):
    d, r = passing
    assert r.returncode == 0, r.stderr
    xml = valid(d / "run.xml")
    assert failures(xml) == []
    got = cases(xml)
    assert "simulation/stated_beta10" in got
    hyp = got[f"checks/{HYP}"]
    assert hyp.is_passed and hyp.system_out.startswith("NOT GUARANTEED: ")
    suite = next(iter(xml))
    props = {p.name: p.value for p in suite.properties()}
    assert props[f"verdict: {HYP}"] == "NOT GUARANTEED" and props["verdict: Corollary 1"] == "PASS"
    rows = {k: v for k, v in props.items() if k.startswith(f"{HYP}: ")}
    assert len(rows) >= 10 and any("holds (default) no" in v for v in rows.values())
    assert all("holds (default) yes" in v or "holds (default) no" in v for v in rows.values())


def test_a_failing_check_is_exactly_that_failure(failing):
    d, r = failing
    assert r.returncode == 1, r.stderr
    xml = valid(d / "run.xml")
    assert failures(xml) == ["checks/Corollary 1"]
    fail = [x for x in cases(xml)["checks/Corollary 1"].result if isinstance(x, Failure)][0]
    assert "\n" not in fail.message and "q_tilde(T)" in fail.message
    assert xml.failures == 1 and xml.errors == 0


def test_check_with_require_guarantee_fails_the_hypotheses_too(passing, tmp_path):
    d, _ = passing
    out = tmp_path / "check.xml"
    r = harness("check", str(d / "out"), "--require-guarantee", "--junit", str(out))
    assert r.returncode == 1
    xml = valid(out)
    assert failures(xml) == [f"checks/{HYP}"]
    r = harness("check", str(d / "out"), "--junit", str(out))
    assert r.returncode == 0 and failures(valid(out)) == []


def test_bad_input_still_writes_a_valid_file_with_the_error(tmp_path):
    out = tmp_path / "bad.xml"
    r = harness("paper", "--T", "0.05", "--plant", str(tmp_path / "none.fmu"), "-o", str(tmp_path / "o"),
                "--junit", str(out))
    assert r.returncode == 2
    xml = valid(out)
    errs = [c for s in xml for c in s if any(isinstance(x, Error) for x in c.result)]
    assert len(errs) == 1 and "none.fmu" in errs[0].result[0].message


def paper_under_way(tmp_path: Path, out: Path) -> subprocess.Popen:
    """A short paper run with --junit out, returned once its sweep has run for a second."""
    p = subprocess.Popen([sys.executable, "-m", "harness", "paper", "--T", "3", *SHORT, "-o", str(tmp_path / "o"),
                          "--junit", str(out)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        assert p.stdout is not None
        while "steps =" not in p.stdout.readline():  # the plan is printed: the sweep starts
            assert p.poll() is None, p.stderr.read() if p.stderr else ""
        time.sleep(1.0)
    except BaseException:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        raise
    return p


def test_ctrl_c_leaves_a_valid_file(tmp_path):
    out = tmp_path / "int.xml"
    p = paper_under_way(tmp_path, out)
    try:
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, err
    xml = valid(out)
    errs = [f"{c.classname}/{c.name}" for s in xml for c in s if any(isinstance(x, Error) for x in c.result)]
    assert "harness/command" in errs and "interrupted" in out.read_text()
    assert not list(tmp_path.glob(".int.xml.*"))


def test_campaign_junit(tmp_path):
    from harness.campaign import spec as spec_mod
    spec = tmp_path / "spec.toml"
    spec.write_text(spec_mod.example(2, 0.05))
    out = tmp_path / "c.xml"
    r = harness("campaign", str(spec), "-o", str(tmp_path / "out"), "--no-progress", "--no-analysis",
                "--workers", "1", "--junit", str(out))
    assert r.returncode == 0, r.stderr
    xml = valid(out)
    names = set(cases(xml))
    assert {"campaign/beta = 2", "campaign/beta = 10"} <= names
    assert failures(xml) == [] and all(n.startswith("campaign") for n in names)
    assert all("2 runs" in (c.system_out or "") for s in xml for c in s if c.classname == "campaign")


# ------------------------------------------------------------------------ verdict words (exit status)

WORD = re.compile(r"^  (PASS|FAIL|NOT GUARANTEED|n/a)\s+(.+?)\s{2}", re.M)


def console_rows(stdout: str) -> dict[str, str]:
    return {m.group(2).strip(): m.group(1) for m in WORD.finditer(stdout)}


@pytest.mark.parametrize("require", [False, True])
def test_every_printed_fail_goes_with_a_non_zero_exit(passing, failing, tmp_path, require):
    """Over the CLI's outputs: console, report.md, checks.json and JUnit agree row by row, FAIL is
    printed exactly when the exit status is 1, and a row that does not decide it is not FAIL."""
    for d, run in (passing, failing):
        # the run's own console first (made without --require-guarantee)
        assert ("FAIL" in run.stdout + run.stderr) == (run.returncode == 1), run.stdout
        assert re.search(r"^  NOT GUARANTEED +Theorem 2", run.stdout, re.M)
        extra = ["--require-guarantee"] if require else []
        xml_path = tmp_path / f"{d.name}.xml"
        r = harness("report", str(d / "out"), "--junit", str(xml_path), *extra)
        rows = console_rows(r.stdout)
        assert len(rows) == 7, r.stdout
        printed_fail = "FAIL" in r.stdout or "FAIL" in (d / "out" / "report.md").read_text()
        assert printed_fail == (r.returncode == 1), (r.stdout, r.returncode)
        doc = json.loads((d / "out" / "checks.json").read_text())
        assert {c["name"]: c["verdict"] for c in doc["checks"]} == rows
        assert doc["exit_pass"] == (r.returncode == 0)
        for c in doc["checks"]:
            assert (c["verdict"] == "FAIL") == (not c["passed"] and c["decides_exit"])
        report = (d / "out" / "report.md").read_text()
        for name, word in rows.items():
            cell = f"**{word}**" if word in ("FAIL", "NOT GUARANTEED") else word
            assert f"| {name} | {cell} |" in report, (name, word)
        xml = valid(xml_path)
        assert failures(xml) == sorted(f"checks/{n}" for n, w in rows.items() if w == "FAIL")
        assert rows[HYP] == ("FAIL" if require else "NOT GUARANTEED")


def test_the_schema_refuses_what_jenkins_would_not_read(failing, tmp_path):
    """The validation can fail: a suite without its failures count, a testcase without a name."""
    d, _ = failing
    text = (d / "run.xml").read_text()
    for broken in (re.sub(r'(<testsuite [^>]*?) failures="\d+"', r"\1", text, count=1),
                   re.sub(r'(<testcase) name="[^"]*"', r"\1", text, count=1)):
        assert broken != text
        bad = tmp_path / "bad.xml"
        bad.write_text(broken)
        assert not SCHEMA.validate(etree.parse(str(bad)))


def test_design_run_has_one_suite_per_run(tmp_path):
    """design --run: the designed and the given gains, two runs, two testsuites in one file."""
    scen = json.loads((ROOT / "harness" / "scenarios" / "paper.json").read_text())
    scen.update(name="short", T=0.3, betas=[10], cases=[c for c in scen["cases"] if c["name"] == "stated"])
    path = tmp_path / "short.json"
    path.write_text(json.dumps(scen))
    out = tmp_path / "design.xml"
    r = harness("design", str(path), "-o", str(tmp_path / "gains.json"), "--run", str(tmp_path / "runs"),
                "-j", "2", "--junit", str(out))
    xml = valid(out)
    suites = [s.name for s in xml]
    assert suites == ["run short-designed", "run short"], suites
    designed, given = list(xml)
    hyp = {s.name: next(c for c in s if c.name == HYP) for s in xml}
    # the designed gains satisfy (35)-(38) and their run requires it; the given ones do not
    assert hyp["run short-designed"].is_passed and "PASS" in hyp["run short-designed"].system_out
    assert hyp["run short"].system_out.startswith("NOT GUARANTEED")
    assert r.returncode == (1 if failures(xml) else 0), (r.returncode, failures(xml))


def test_an_unwritable_junit_path_is_bad_input_before_the_run(tmp_path):
    (tmp_path / "file").write_text("")
    r = harness("paper", "--T", "0.05", *SHORT, "-o", str(tmp_path / "o"), "--junit", str(tmp_path / "file" / "j.xml"))
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and "cannot write the JUnit file" in err[0]
    assert not (tmp_path / "o").exists()  # nothing ran


def test_campaign_runs_that_did_not_end_ok_are_testcases_not_failures(tmp_path):
    """A diverged or failed run is a finding of the campaign (it exits 0): its testcase passes and
    says so; the per-beta testcases count every status."""
    from harness.campaign.command import junit_cases
    from harness.output.junit import Report
    (tmp_path / "samples.csv").write_text(
        "sample,beta,max_q_tilde_deg,status,reason\n0,2.0,1.5,ok,\n0,10.0,,diverged,|q| above 1e3 rad at t = 0.01 s\n"
        "1,2.0,,failed,fmi2DoStep: the state diverges\n1,10.0,0.5,ok,\n")
    rep = Report(tmp_path / "c.xml")
    junit_cases(rep.suite("campaign spec.toml"), tmp_path)
    xml = valid(rep.close())
    got = cases(xml)
    assert failures(xml) == [] and xml.errors == 0
    assert got["campaign/beta = 2"].system_out == "2 runs: 1 ok, 0 diverged, 1 failed"
    assert got["campaign/beta = 10"].system_out == "2 runs: 1 ok, 1 diverged, 0 failed"
    out = got["campaign.runs/sample 0, beta = 10"].system_out
    assert out.startswith("run diverged (a finding of the campaign") and "1e3 rad" in out
    assert got["campaign.runs/sample 1, beta = 2"].system_out.startswith("run failed (a finding")
    assert "FAIL" not in rep.path.read_text()   # the word of what exits 1
    assert len(got) == 4


def test_sigterm_stops_like_ctrl_c_and_leaves_a_valid_file(tmp_path):
    """A CI job cancelled or timed out: SIGTERM to the command (and its workers, as a runner
    sends it to the process group) leaves the JUnit file and exits as Ctrl-C does."""
    out = tmp_path / "term.xml"
    p = paper_under_way(tmp_path, out)
    try:
        t0 = time.monotonic()
        os.killpg(p.pid, signal.SIGTERM)
        _, err = p.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode in (1, 130), err   # interrupted, or a run whose worker was killed
    assert took < 20
    xml = valid(out)
    errs = [c for s in xml for c in s if any(isinstance(x, Error) for x in c.result)]
    assert errs and not (tmp_path / "o" / "summary.json").exists()
