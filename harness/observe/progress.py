"""A progress bar on stderr over the cases of a sweep: percent of the planned work, rate (steps
per second, for fixed-step schemes), time left, cases done. The work of a case is its planned steps (a variable-step scheme reports its share of
them by simulated time: harness.observe.observers.ProgressReporter)."""
from __future__ import annotations

import sys
import time
from typing import TextIO


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "--:--"
    s = int(round(s))
    h, r = divmod(s, 3600)
    m, s = divmod(r, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A progress bar on stderr: percent of steps, rate, time left, cases done."""

    def __init__(self, total_steps: int, n_cases: int, enabled: bool | None = None,
                 stream: TextIO | None = None, fixed_steps: bool = True) -> None:
        """fixed_steps False: the work is simulated time (a variable-step scheme), so no steps
        per second: its planned steps are no step count."""
        self.fixed_steps = fixed_steps
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = self.tty if enabled is None else enabled
        self.total = max(1, total_steps)
        self.n_cases = n_cases
        self.done = 0
        self.cases_done = 0
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._width = 0

    def add(self, steps: int) -> None:
        self.done += steps
        self._maybe_draw()

    def case_done(self, name: str, wall_s: float | None = None) -> None:
        self.cases_done += 1
        if self.enabled and not self.tty:
            extra = f" in {wall_s:.1f} s" if wall_s is not None else ""
            self._line(f"finished {name}{extra} ({self.cases_done}/{self.n_cases}); {self._text()}")
        elif self.tty:
            self._maybe_draw(force=True)

    def _text(self) -> str:
        el = time.perf_counter() - self.t0
        frac = min(1.0, self.done / self.total)
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        bar = "#" * int(frac * 24)
        speed = f"{rate / 1e6:6.3f} Msteps/s  " if self.fixed_steps else ""
        return (f"{100 * frac:5.1f}% [{bar:<24}] {speed}"
                f"elapsed {_fmt_time(el)}  left {_fmt_time(eta)}  cases {self.cases_done}/{self.n_cases}")

    def _line(self, s: str) -> None:
        self.stream.write(s + "\n")
        self.stream.flush()

    def _maybe_draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if force or now - self._last >= 0.2:
                s = self._text()
                self.stream.write("\r" + s + " " * max(0, self._width - len(s)))
                self.stream.flush()
                self._width = len(s)
                self._last = now
        elif force or now - self._last >= 10.0:
            self._line(self._text())
            self._last = now

    def close(self) -> None:
        if self.enabled and self.tty and self._width:
            self.stream.write("\r" + self._text() + "\n")
            self.stream.flush()
