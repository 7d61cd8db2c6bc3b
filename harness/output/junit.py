"""JUnit XML of a command (``--junit FILE``): what Jenkins, GitLab and GitHub show as test results.

One ``<testsuite>`` per run (``run``, ``paper``, ``check``, ``campaign``; ``design --run`` has two,
the designed and the given gains), inside one ``<testsuites>``. A run's testcases: one per
simulated case (classname ``simulation``), one per check row (classname ``checks``), one per
campaign beta and one per campaign run that did not end ``ok`` (classname ``campaign``). A
testcase has a ``<failure>`` exactly when its row makes the command exit 1 (the words of
harness/output/verdict.py): a row that reads NOT GUARANTEED, or a campaign run that diverged,
passes with its word and reason in ``<system-out>``. A command that stops early (Ctrl-C, a
failed run, bad input) gets an ``<error>`` testcase with its one-line message. The suite's
``<property>`` elements: the scenario, the FMUs, every row's verdict word and each row of
Theorem 2's hypotheses (35)-(38).

The file is written atomically (a temporary file renamed over it) when the command ends,
however it ends (SIGTERM, what a CI runner sends a cancelled job, stops it as Ctrl-C does); the elements and attributes are those of the schema Jenkins' xUnit plugin
uses (junit-10.xsd).
"""
from __future__ import annotations

import math
import os
import socket
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from xml.etree import ElementTree as ET

from harness.output import verdict


@dataclass
class Case:
    name: str
    classname: str
    time_s: float = 0.0
    failure: str | None = None   # one line: the testcase failed (the command exits 1 for it)
    error: str | None = None     # one line: the command could not finish this
    output: str = ""             # <system-out>: the row's word and detail


@dataclass
class Suite:
    name: str
    started: float = field(default_factory=time.time)
    cases: list[Case] = field(default_factory=list)
    properties: list[tuple[str, str]] = field(default_factory=list)

    def prop(self, name: str, value: Any) -> None:
        self.properties.append((name, str(value)))

    def add(self, case: Case) -> Case:
        self.cases.append(case)
        return case


def one_line(text: str) -> str:
    return " ".join(str(text).split())


class Report:
    """The suites of one command, written to `path` by close()."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.suites: list[Suite] = []

    def suite(self, name: str) -> Suite:
        s = Suite(name)
        self.suites.append(s)
        return s

    def add_checks(self, suite: Suite, checks: list | None, note: str | None,
                   require_guarantee: bool = False) -> None:
        """A testcase per check row (a <failure> when it decides the exit status), the rows'
        words and Theorem 2's rows as properties; one failing testcase when the checks are
        unavailable."""
        if checks is None:
            suite.add(Case("checks", "checks", failure=one_line(f"checks unavailable: {note}")))
            return
        suite.prop("require_guarantee", "true" if require_guarantee else "false")
        for c in checks:
            word = verdict.word(c, require_guarantee)
            suite.prop(f"verdict: {c.name}", word)
            suite.add(Case(c.name, "checks", failure=one_line(c.detail) if word == verdict.FAIL else None,
                           output=f"{word}: {one_line(c.detail)}"))
            if verdict.kind(c) == "hypothesis":
                for r in c.table or []:
                    suite.prop(f"{c.name}: {r.get('eq', '')} {r.get('gain', '')}".strip(), hypothesis_value(r))

    def add_error(self, error: str) -> None:
        """The one line of a command that stopped early, as an <error> testcase of the last suite."""
        target = self.suites[-1] if self.suites else self.suite("rled-harness")
        target.add(Case("command", "harness", error=one_line(error)))

    def close(self, error: str | None = None) -> Path:
        """Write the file (atomically); error: the one line of a command that stopped early."""
        if error is not None:
            self.add_error(error)
        write_atomic(self.path, render(self.suites))
        return self.path


def hypothesis_value(row: dict[str, Any]) -> str:
    lo, hi = row.get("required (min..max over readings)", [math.nan, math.nan])
    return (f"value {_num(row.get('value'))}; required {_num(row.get('required (default)'))} (default reading), "
            f"{_num(lo)}..{_num(hi)} over readings; holds (default) {_yes(row.get('holds (default)'))}; "
            f"holds (every reading) {_yes(row.get('holds (every reading)'))}; failing readings "
            f"{row.get('failing readings', 'none')}")


def _num(v: Any) -> str:
    return f"{v:.6g}" if isinstance(v, (int, float)) else str(v)


def _yes(v: Any) -> str:
    return "yes" if v else "no"


def _time(seconds: float) -> str:
    return f"{max(0.0, seconds):.3f}"


def render(suites: list[Suite]) -> bytes:
    root = ET.Element("testsuites", name="rled-harness")
    totals = {"tests": 0, "failures": 0, "errors": 0}
    total_time = 0.0
    for s in suites:
        n_fail = sum(1 for c in s.cases if c.failure is not None)
        n_err = sum(1 for c in s.cases if c.error is not None)
        elapsed = time.time() - s.started
        total_time += elapsed
        el = ET.SubElement(root, "testsuite", name=s.name, tests=str(len(s.cases)), failures=str(n_fail),
                           errors=str(n_err), skipped="0", time=_time(elapsed),
                           timestamp=datetime.fromtimestamp(s.started, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"),
                           hostname=socket.gethostname())
        if s.properties:
            props = ET.SubElement(el, "properties")
            for k, v in s.properties:
                ET.SubElement(props, "property", name=k, value=v)
        for c in s.cases:
            tc = ET.SubElement(el, "testcase", name=c.name, classname=c.classname, time=_time(c.time_s))
            if c.failure is not None:
                ET.SubElement(tc, "failure", message=c.failure, type="check").text = c.failure
            if c.error is not None:
                ET.SubElement(tc, "error", message=c.error, type="stopped").text = c.error
            if c.output:
                ET.SubElement(tc, "system-out").text = c.output
        totals["tests"] += len(s.cases)
        totals["failures"] += n_fail
        totals["errors"] += n_err
    for k, v in totals.items():
        root.set(k, str(v))
    root.set("time", _time(total_time))
    ET.indent(root)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_ACTIVE: Report | None = None


def active() -> Report | None:
    """The report of the command being run (None without --junit)."""
    return _ACTIVE


def begin(path: str | Path | None) -> Report | None:
    """Open the command's report; None when there is no path or one is open already (a command
    that runs others, design --run, owns the file). OSError when the file cannot be written."""
    global _ACTIVE
    if path is None or _ACTIVE is not None:
        return None
    report = Report(path)
    if report.path.is_dir():
        raise IsADirectoryError(21, "it is a folder")
    report.path.parent.mkdir(parents=True, exist_ok=True)
    fd, probe = tempfile.mkstemp(prefix=f".{report.path.name}.", suffix=".tmp", dir=report.path.parent)
    os.close(fd)
    os.unlink(probe)
    _ACTIVE = report
    return report


def end(report: Report | None, error: str | None = None) -> None:
    global _ACTIVE
    if report is None:
        return
    _ACTIVE = None
    report.close(error)
