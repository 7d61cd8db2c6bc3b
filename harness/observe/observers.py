"""The observers every scheme's run goes through (harness/observe/__init__.py)."""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from harness.observe.block import Block
from harness.system.errors import DivergenceError
from harness.system.layout import CHECKED, LIMITS, N_COLUMNS, base_name, unit


class Observer:
    """Called by a scheme: block() for each block of rows, peak_inside() for a peak of
    ||q_tilde|| between two rows (on the curves the controller saw), summary() at the end."""

    def block(self, b: Block) -> None:
        pass

    def block_failed(self, b: Block) -> None:
        """A block in which an FMU call failed (the run stops): its valid rows, nothing recorded."""

    def peak_inside(self, value: float, t: float) -> None:
        pass

    def summary(self) -> dict[str, Any]:
        return {}


class Observers(Observer):
    """Several observers, called in order (the guard first: a runaway block is not recorded)."""

    def __init__(self, *obs: Observer) -> None:
        self.obs = obs

    def block(self, b: Block) -> None:
        for o in self.obs:
            o.block(b)

    def block_failed(self, b: Block) -> None:
        for o in self.obs:
            o.block_failed(b)

    def peak_inside(self, value: float, t: float) -> None:
        for o in self.obs:
            o.peak_inside(value, t)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for o in self.obs:
            out.update(o.summary())
        return out


class DivergenceGuard(Observer):
    """Raises DivergenceError at the first row with a non-finite or runaway value among the FMUs'
    outputs (layout.CHECKED): |I_P| > max_abs_I_P, |u_P| > max_abs_u_P, |q| > max_abs_q.
    hint: appended to the message (e.g. a step above the scheme's limit)."""

    def __init__(self, name: str, limits: dict[str, float], hint: str = "") -> None:
        self.name, self.limits, self.hint = name, limits, hint
        self.bound = {c: self.limits[key] for c in CHECKED for grp, key in LIMITS if base_name(c) == grp}
        self._cols: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _columns(self, index: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
        got = self._cols.get(id(index))
        if got is None:
            cols = np.array([index[c] for c in CHECKED], dtype=np.intp)
            bound = np.array([self.bound.get(c, np.finfo(float).max) for c in CHECKED])
            got = self._cols[id(index)] = (cols, bound)
        return got

    def block(self, b: Block) -> None:
        cols, bound = self._columns(b.index)
        if b.valid == len(b.rows) and (b.amax[cols] <= bound).all():  # False for NaN
            return
        full = b.rows[:b.valid][:, cols]
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(full) | (np.abs(full) > bound)
        rows = np.nonzero(bad.any(axis=1))[0]
        if rows.size:
            r = int(rows[0])
            self._raise(b, r, CHECKED[int(np.nonzero(bad[r])[0][0])])
        if b.valid < len(b.rows):
            r = b.valid
            for c in b.partial:
                v = b.rows[r, b.index[c]]
                if not math.isfinite(v) or abs(v) > self.bound.get(c, math.inf):
                    self._raise(b, r, c)

    block_failed = block

    def _raise(self, b: Block, r: int, col: str) -> None:
        v = float(b.rows[r, b.index[col]])
        if not math.isfinite(v):
            what = f"{col} = {v!r} (not finite)"
        else:
            lim = self.bound[col]
            what = f"|{col}| = {abs(v):.4g} {unit(col)} exceeds the runaway limit {lim:.4g} {unit(col)}"
        raise DivergenceError(f"{self.name}: diverged at t = {float(b.t[r]):.9g} s (step {int(b.k[r])}): "
                              f"{what}{self.hint}")


class Extrema(Observer):
    """max ||q_tilde|| (first time it is reached), ||q_tilde(T)||, peak |u_P| and |I_P|, over
    every row (not only the recorded ones), and the peaks reported between rows."""

    def __init__(self) -> None:
        self.max_qt, self.t_max_qt = -1.0, 0.0
        self.inside: tuple[float, float] | None = None
        self.peak_u = np.zeros(2)
        self.peak_I = np.zeros(2)
        self.qt_T = math.nan

    def block(self, b: Block) -> None:
        jm = b.j_max
        if b.q_tilde_norm[jm] > self.max_qt:
            self.max_qt, self.t_max_qt = float(b.q_tilde_norm[jm]), float(b.t[jm])
        ix = b.index
        self.peak_u = np.maximum(self.peak_u, b.amax[[ix["u_P[1]"], ix["u_P[2]"]]])
        self.peak_I = np.maximum(self.peak_I, b.amax[[ix["I_P[1]"], ix["I_P[2]"]]])
        if b.final:
            self.qt_T = float(b.q_tilde_norm[-1])

    def peak_inside(self, value: float, t: float) -> None:
        if self.inside is None or (value, t) > self.inside:
            self.inside = (value, t)

    def summary(self) -> dict[str, Any]:
        peak = (self.max_qt, self.t_max_qt)
        if self.inside is not None:
            peak = max(peak, self.inside)
        ex = {"max_q_tilde_norm": peak[0], "t_max_q_tilde_norm": peak[1], "q_tilde_norm_T": self.qt_T,
              "peak_abs_u_P": self.peak_u.tolist(), "peak_abs_I_P": self.peak_I.tolist(),
              "max_q_tilde_norm_deg": math.degrees(peak[0]), "q_tilde_norm_T_deg": math.degrees(self.qt_T)}
        return {"extrema": ex}


T_SETTLED = 0.1   # s: DriveStats judges the voltage after the start's transient


class DriveStats(Observer):
    """On a drive, over every row (every sample of a fixed-step run): the fraction of the rows
    after T_SETTLED in which a channel's commanded u_P is at or beyond the amplifier's limit u_max
    (None without a limit), the RMS of the commanded u_P over both channels after T_SETTLED, and
    max ||q_tilde|| over the last half of [0, T]."""

    def __init__(self, u_max: float, T: float) -> None:
        self.u_max, self.T = u_max, T
        self.n = self.n_sat = 0
        self.sum_sq = 0.0
        self.late = -math.inf

    def block(self, b: Block) -> None:
        rows = b.rows[:b.valid]
        t = b.t[:b.valid]
        ix = b.index
        u = rows[:, [ix["u_P[1]"], ix["u_P[2]"]]][t > T_SETTLED]
        self.n += len(u)
        self.sum_sq += float(np.sum(u * u))
        if self.u_max > 0.0:
            self.n_sat += int(np.count_nonzero(np.any(np.abs(u) >= self.u_max, axis=1)))
        late = b.q_tilde_norm[:b.valid][t >= 0.5 * self.T]
        if late.size:
            self.late = max(self.late, float(late.max()))

    def summary(self) -> dict[str, Any]:
        sat = self.n_sat / self.n if self.n and self.u_max > 0.0 else None
        rms = math.sqrt(self.sum_sq / (2 * self.n)) if self.n else None
        late = math.degrees(self.late) if math.isfinite(self.late) else None
        return {"drive": {"saturated_fraction": sat, "u_P_rms_V": rms, "max_q_tilde_late_deg": late,
                          "rows_after_settling": self.n}}


def log_indices(n: int, per_decade: int) -> np.ndarray:
    """About per_decade log-spaced step indices in 1 .. n (sorted, unique)."""
    if per_decade <= 0 or n < 1:
        return np.empty(0, dtype=np.int64)
    m = int(math.ceil(math.log10(n) * per_decade)) + 1 if n > 1 else 1
    k = np.sort(np.round(np.logspace(0.0, math.log10(n), m)).astype(np.int64))
    # np.unique's result, without it: numpy's unique imports numpy.ma (20-30 ms a process)
    return k[np.r_[True, k[1:] != k[:-1]]]


def recording_stride(T: float, h: float, max_rows: int, max_dt: float) -> int:
    dt = min(max_dt, T / max_rows)
    return max(1, int(math.floor(dt / h * (1.0 + 1e-9))))


class Recorder(Observer):
    """The recorded rows (layout.COLUMNS); subclasses choose them."""

    def __init__(self) -> None:
        self.kept: list[np.ndarray] = []

    def keep(self, b: Block, sel: np.ndarray) -> None:
        if sel.size:
            self.kept.append(b.recorded(sel))

    def rows(self) -> np.ndarray:
        return np.concatenate(self.kept) if self.kept else np.empty((0, N_COLUMNS))


class StepRecorder(Recorder):
    """Fixed steps: every stride-th step, about log_per_decade log-spaced step indices per decade
    (the first microseconds' transient) and the last row; each row once, in order."""

    def __init__(self, stride: int, n_steps: int, log_per_decade: int) -> None:
        super().__init__()
        self.stride = stride
        self.log_k = log_indices(n_steps, log_per_decade)

    def block(self, b: Block) -> None:
        m = len(b.rows)
        k0 = int(b.k[0])
        pick = np.zeros(m, dtype=bool)
        pick[-k0 % self.stride::self.stride] = True
        lk = self.log_k
        pick[lk[(lk >= k0) & (lk < k0 + m)] - k0] = True
        if b.final:
            pick[m - 1] = True
        self.keep(b, np.flatnonzero(pick))

    def summary(self) -> dict[str, Any]:
        return {"stride": self.stride}


MOVE = 0.01  # TimeRecorder: a row is also kept when an electrical signal moved by this (relative)


class TimeRecorder(Recorder):
    """Variable steps (the explicit rule in time): the first and the last row, and each one at
    least min(max_dt, T/max_rows) after the last kept one, or at least the factor
    10^(1/log_per_decade) later (so the short first steps, log-spaced in time, are all there),
    or where the signals move fast: u_P[i] or I_P[i] differs from its value in the last kept row
    by more than MOVE times the larger |value| of the two (so a transient is drawn, not
    skipped: an error-controlled scheme takes short steps there, and each is kept).
    every_step: every row."""

    def __init__(self, T: float, max_rows: int, max_dt: float, log_per_decade: int, every_step: bool = False) -> None:
        super().__init__()
        self.dt = min(max_dt, T / max_rows)
        self.grow = 10.0 ** (1.0 / log_per_decade)
        self.every_step = every_step
        self.last: float | None = None
        self.last_x: list[float] | None = None

    def block(self, b: Block) -> None:
        if self.every_step:
            self.keep(b, np.arange(len(b.rows)))
            return
        cols = [b.index[c] for c in MOVING]
        self.keep(b, self.select(b.t, b.final, b.rows[:, cols]))

    def select(self, t: np.ndarray, final: bool, x: np.ndarray | None = None) -> np.ndarray:
        """The indices of the rows at times t to keep (final: t ends the run; x: the electrical
        signals of the rows, one row each, or None: by time only)."""
        m = len(t)
        sel = []
        xs = x.tolist() if x is not None else None
        prev = self.last_x
        for j in range(m):
            tk = float(t[j])
            if self.last is None:       # the first row of the run
                keep = True
            elif final and j == m - 1:
                keep = True
            elif tk - self.last >= self.dt or tk >= self.grow * self.last:
                keep = True
            else:
                keep = xs is not None and prev is not None and _moved(xs[j], prev)
            if keep:
                sel.append(j)
                self.last = tk
                if xs is not None:
                    prev = xs[j]
        self.last_x = prev
        return np.asarray(sel, dtype=np.int64)

    def summary(self) -> dict[str, Any]:
        return {"stride": 1}


MOVING = ("u_P[1]", "u_P[2]", "I_P[1]", "I_P[2]")   # the signals of TimeRecorder's MOVE rule


def _moved(x: list[float], last: list[float]) -> bool:
    """Whether a signal of x differs from last by more than MOVE times the larger |value| (a
    plain loop: this runs for every macro step of a Newton run, a generator cost 5 % of it)."""
    for a, b in zip(x, last):
        d = a - b
        m = a if a >= 0.0 else -a
        mb = b if b >= 0.0 else -b
        if (d if d >= 0.0 else -d) > MOVE * (m if m >= mb else mb):
            return True
    return False


def time_rule(t: np.ndarray, T: float, max_rows: int, max_dt: float, log_per_decade: int,
              x: np.ndarray | None = None) -> np.ndarray:
    """The rows of a whole variable-step run at times t that TimeRecorder keeps (x: the rows'
    MOVING signals, one row each; None: by time only)."""
    return TimeRecorder(T, max_rows, max_dt, log_per_decade).select(t, True, x)


class ProgressReporter(Observer):
    """progress(units): the share of the case's work done since the last call, in units of which
    the whole case has n_units (its planned steps): steps for a fixed-step scheme, simulated time
    scaled to n_units for a variable-step one."""

    def __init__(self, progress: Callable[[float], None] | None, n_units: int, T: float, fixed_steps: bool) -> None:
        self.progress, self.n_units, self.T, self.fixed = progress, n_units, T, fixed_steps
        self.t_last = 0.0

    def block(self, b: Block) -> None:
        if self.progress is None:
            return
        if self.fixed:
            self.progress(b.steps)
        else:
            self.progress(self.n_units * (b.t_done - self.t_last) / self.T)
            self.t_last = b.t_done
