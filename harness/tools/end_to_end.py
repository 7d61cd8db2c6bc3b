"""One end-to-end run of ``python -m harness`` in a subprocess, timed: the paper (``harness paper``)
and a campaign (``harness campaign``), from this checkout or from another one (``root``: the
subprocess's cwd, whose ``harness`` package then comes before the installed one on sys.path).
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from harness.system.paths import ROOT


def last_line(r: subprocess.CompletedProcess) -> str:
    return ((r.stderr or "").strip().splitlines() or (r.stdout or "").strip().splitlines() or ["(no message)"])[-1]


def paper_command(coupling: str, out: Path, fmi: int | None = 2) -> list[str]:
    """``harness paper`` as the bench runs it; fmi None: without --fmi (a revision before it)."""
    cmd = [sys.executable, "-m", "harness", "paper", "-o", str(out), "--no-progress", "--coupling", coupling]
    return cmd + ([] if fmi is None else ["--fmi", str(fmi)])


def paper_outcome(out: Path) -> dict[str, Any]:
    """What a paper run reported: the checks' verdict, its plant doSteps, the largest monolithic
    deviation (from summary.json and checks.json)."""
    summ = json.loads((out / "summary.json").read_text())
    chk = json.loads((out / "checks.json").read_text())
    mono = next((c for c in chk["checks"] if c["name"] == "monolithic agreement"), None)
    return {"all_pass": chk.get("observed_pass", chk["all_pass"]),
            "plant_steps": sum(int(c.get("counts", {}).get("plant_steps", c["n_steps"])) for c in summ["cases"]),
            "max_mono_relative": max(row["relative"] for row in mono["table"]) if mono else None}


def run_paper(coupling: str, out: Path, fmi: int | None = 2, root: Path = ROOT,
              env: dict[str, str] | None = None) -> dict[str, Any]:
    """One ``python -m harness paper`` in a subprocess (cwd root): its wall time and what it reported."""
    cmd = paper_command(coupling, out, fmi)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 1):  # 1: a check failed (reported below); anything else: no result
        raise RuntimeError(f"{' '.join(cmd[1:])} exited {r.returncode}: {last_line(r)}")
    return {"wall_s": wall, "exit": r.returncode, **paper_outcome(out)}


def campaign_command(spec: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "harness", "campaign", str(spec), "-o", str(out), "--no-progress"]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_campaign(spec: Path, out: Path, root: Path = ROOT, env: dict[str, str] | None = None) -> dict[str, Any]:
    """One ``python -m harness campaign SPEC -o OUT`` (analysis included) in a subprocess (cwd
    root) on a new OUT: its wall time and the sha256 of its samples.csv."""
    if out.exists():
        raise RuntimeError(f"{out} exists: the campaign would resume it instead of running")
    cmd = campaign_command(spec, out)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=root, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[1:])} exited {r.returncode}: {last_line(r)}")
    return {"wall_s": wall, "exit": r.returncode, "samples_sha256": sha256(out / "samples.csv")}
