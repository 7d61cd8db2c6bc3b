"""The harness under a killed run and an interrupted sweep (the bad-input exits 2 are in
test_harness_cli.py: missing / not-a-zip / truncated / swapped FMUs, a missing variable, scenario
keys, types, NaN, an unwritable folder).

- SIGKILL in the middle of a run whose output folder holds an earlier COMPLETE result: what is
  left is not a result (`harness check` exits 2, no summary.json), never the old summary next to
  new, partial CSVs, and no half-written file.
- SIGINT to the process group (what Ctrl-C in a terminal sends) during a parallel sweep: exit 130,
  one message naming the cases that finished and those that did not, no summary.json, and no
  worker process left behind.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

from harness.system import paths

SHORT = ["--betas", "2", "--cases", "caption", "--no-check", "--no-progress"]


def harness(*argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "harness", *argv], cwd=paths.ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, **kw)


def wait_for(pred, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def group_gone(pgid: int, timeout: float = 10.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_killed_run_leaves_no_result_that_passes(tmp_path):
    out = tmp_path / "o"
    p = harness("paper", "--T", "0.003", *SHORT, "-o", str(out))
    assert p.wait(60) == 0, p.stderr.read()
    assert (out / "summary.json").is_file()
    # a long run into the same folder (beta = 10: ~2.6e6 steps per case), killed mid-way
    p = harness("paper", "--T", "1", "--betas", "10,4", "--cases", "caption,zero", "--no-check", "--no-progress",
                "-j", "2", "-o", str(out))
    wait_for(lambda: p.stdout.readline().startswith("scenario "), 60, "the run to start")
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(30)
    assert group_gone(p.pid)
    assert not (out / "summary.json").exists()
    for csv in out.glob("*.csv"):  # whatever CSV is there is whole (written to .*.tmp, then renamed)
        lines = csv.read_text().splitlines()
        assert lines and all(len(ln.split(",")) == len(lines[0].split(",")) for ln in lines), csv
    chk = subprocess.run([sys.executable, "-m", "harness", "check", str(out)], cwd=paths.ROOT,
                         capture_output=True, text=True, timeout=60)
    assert chk.returncode == 2, chk.stdout + chk.stderr
    lines = chk.stderr.strip().splitlines()
    assert len(lines) == 1 and "summary.json" in lines[0], chk.stderr


FINISHED_BETA2 = re.compile(r"(?<!not )\bfinished caption_beta2\b")


def test_interrupted_sweep_stops_its_workers_and_names_what_finished(tmp_path):
    out = tmp_path / "o"
    # beta = 2 (T / 4.9 us = 0.6e6 steps) finishes long before beta = 10 (7.7e6 steps)
    p = harness("paper", "--T", "3", "--betas", "2,10", "--cases", "caption", "--no-check", "--progress",
                "-j", "2", "-o", str(out))
    seen = []
    try:
        # --progress without a terminal: one line "finished <case> ..." when the parent has the
        # case's result (its CSV alone is not enough: the parent collects results every 0.1 s);
        # looked for anywhere in a line: other output on stderr (a worker's) may precede it there
        for line in p.stderr:
            seen.append(line)
            if FINISHED_BETA2.search(line):
                break
        assert p.poll() is None, "the sweep finished before it could be interrupted: " + "".join(seen)
        os.killpg(p.pid, signal.SIGINT)
        rc = p.wait(60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    err = "".join(seen) + p.stderr.read()
    assert rc == 130, err
    assert group_gone(p.pid), "a worker survived the interrupt"
    msg = [ln for ln in err.splitlines() if "interrupted" in ln]
    assert len(msg) == 1, err
    assert "finished caption_beta2" in msg[0] and "not finished caption_beta10" in msg[0], msg[0]
    assert "Traceback" not in err
    assert not (out / "summary.json").exists()
    assert not (out / "caption_beta10.csv").exists()
    assert not list(out.glob(".*.tmp"))
