"""Background processes a test starts (Dask schedulers and workers): stopped, last first."""
from __future__ import annotations

import subprocess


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
