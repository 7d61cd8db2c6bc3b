"""Background processes a test starts (Dask schedulers and workers): stopped, last first."""
from __future__ import annotations

import subprocess
import time
from pathlib import Path


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM to each process still running, newest first; SIGKILL to one that has not exited
    20 s later."""
    for p in reversed(procs):
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def wait_for_file(path: Path, what: str, timeout: float = 60.0) -> None:
    """Until a started process has written path (a scheduler its scheduler file)."""
    t0 = time.monotonic()
    while not path.is_file():
        assert time.monotonic() - t0 < timeout, f"{what} did not start"
        time.sleep(0.1)
