"""The results folder of a run: writing it (atomically) and reading it back.

Layout of ``<out>/``:

``summary.json``  written last, and only when every case has finished::

    {"scenario": <the full scenario mapping, defaults and command-line overrides applied>,
     "cases": [{"name": "caption_beta2", "group": "caption", "beta": 2.0,
                "q_tilde0_deg": [5, -5], "q0": [rad, rad], "q_d0": [rad, rad],
                "h": s, "h_lim": s, "n_steps": int, "T": s, "wall_s": s, "stride": int,
                "csv": "caption_beta2.csv",
                "plant_parameters": {every plant FMU parameter, as used},
                "controller_parameters": {every controller FMU parameter as used, and the
                                          calculated gamma_s, gamma_e, gamma_I, rho_Pm_hat,
                                          Gamma_I[i]},
                "u_bar": [V, V], "I_P0": [A, A],
                "trajectory": {its description, see harness/system/trajectory.py},
                "extrema": {"max_q_tilde_norm": rad, "t_max_q_tilde_norm": s,
                            "q_tilde_norm_T": rad, "peak_abs_u_P": [V, V],
                            "peak_abs_I_P": [A, A]},
                "warnings": [messages the FMUs logged with status Warning]}, ...],
     "fmus": {"plant": {...}, "controller": {...}}, "wall_s": s, "complete": true}

``<case>.csv``  one per case: a header line, then one row per recorded communication point
(every ``stride``-th step, about 100 log-spaced steps per decade of the step index so that the
initial transient of the first microseconds is resolved, and the last step; the times are
therefore not uniformly spaced), SI units (rad, rad/s, A, V), floats written with ``repr``
(shortest text that reads back to the same double)::

    t, q_d[1], q_d[2], q_d_dot[1], q_d_dot[2], q[1], q[2], q_dot[1], q_dot[2],
    I_P[1], I_P[2], u_P[1], u_P[2], s_hat[1], s_hat[2], q_tilde_norm

Each row holds the values at t_k: the plant's outputs, the reference, and the controller's
outputs computed from them (u_P is the voltage applied over [t_k, t_k + h)). The extrema in the
summary are exact over EVERY step, not only the recorded ones.

``trajectory.csv`` a copy of the trajectory file when the scenario's trajectory is a CSV file.

Every file is written to a temporary file in the same folder and renamed (``os.replace``), so a
killed run never leaves a half-written file, and ``summary.json`` comes last: a folder without
it (or with ``"complete": false``) is not a result. ``read_results`` refuses such a folder.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from harness.output import verdict
from harness.system.layout import COLUMNS

SUMMARY = "summary.json"
CASE_KEYS = ("name", "beta", "q_tilde0_deg", "h", "h_lim", "n_steps", "T", "wall_s", "csv",
             "plant_parameters", "controller_parameters", "q0", "q_d0", "trajectory", "extrema")
EXTREMA_KEYS = ("max_q_tilde_norm", "t_max_q_tilde_norm", "q_tilde_norm_T", "peak_abs_u_P", "peak_abs_I_P")


class ResultsError(ValueError):
    """A results folder that cannot be read (one clear line)."""


# ---------------------------------------------------------------------------------------- writing

def atomic_write_bytes(path: str | Path, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and os.replace.
    durable: the data reach the disk before the rename (fsync), so that not even a crash of the
    machine leaves a partial file; False for a copy its reader checks (a killed process still
    leaves the old file or the whole new one; an fsync is a few ms)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)  # mkstemp's 0600 would survive the rename
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_text(path: str | Path, text: str, durable: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), durable)


def csv_text(rows: np.ndarray, columns: tuple[str, ...] = COLUMNS) -> str:
    """The CSV text of a (n, len(columns)) float array, every value as repr(float): the body
    written by the C kernel (harness/coupling/kernels/csvtext.c, the same text byte for byte,
    several times faster), or by csv_text_python when the kernel cannot be built or loaded."""
    # imported here: reading results needs neither harness.coupling nor the FMU wrapper's fmpy
    from harness.coupling.kernels import csvtext
    from harness.coupling.kernels.build import KernelError
    rows = _table(rows, columns)
    try:
        body = csvtext.rows_text(rows)
    except KernelError:
        return csv_text_python(rows, columns)
    return ",".join(columns) + "\n" + body


def _table(rows: np.ndarray, columns: tuple[str, ...]) -> np.ndarray:
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != len(columns):
        raise ValueError(f"expected {len(columns)} columns, got shape {rows.shape}")
    return rows


def csv_text_python(rows: np.ndarray, columns: tuple[str, ...] = COLUMNS) -> str:
    """csv_text in Python (the reference, and the fallback without the C kernel)."""
    rows = _table(rows, columns)
    lines = [",".join(columns)]
    lines.extend(",".join(map(repr, r)) for r in rows.tolist())
    return "\n".join(lines) + "\n"


def write_csv(path: str | Path, rows: np.ndarray) -> None:
    atomic_write_text(path, csv_text(rows))


def _clean(v: Any) -> Any:
    """JSON-able copy: numpy scalars/arrays to Python; non-finite floats refused (strict JSON)."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, np.generic):
        return _clean(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, Path):
        return str(v)
    return v


def write_summary(out: str | Path, scenario: dict[str, Any], cases: list[dict[str, Any]],
                  **extra: Any) -> Path:
    """Write ``summary.json`` (atomically; call it after every CSV is in place)."""
    out = Path(out)
    doc = {"scenario": scenario, "cases": cases, **extra, "complete": True}
    path = out / SUMMARY
    atomic_write_text(path, json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")
    return path


CHECKS = "checks.json"


def write_checks(out: str | Path, checks: list | None, note: str | None, require_guarantee: bool = False) -> Path:
    """Write ``checks.json``: every check's name, verdict, detail and table (for CI and the bench;
    the curves stay in the figures). "verdict" is the row's word (harness/output/verdict.py),
    "decides_exit" whether a failure of the row makes the command exit 1."""
    observed = [c for c in checks or [] if getattr(c, "kind", "observed") == "observed"]
    hyp = [c for c in checks or [] if getattr(c, "kind", "observed") == "hypothesis"]
    doc = {"note": note, "all_pass": bool(checks) and all(c.passed for c in checks),
           "observed_pass": bool(checks) and all(c.passed for c in observed),  # the default exit status
           # Theorem 2 applies: its hypotheses were checked and hold
           "guaranteed": bool(hyp) and all(c.passed for c in hyp),
           "require_guarantee": require_guarantee,
           "exit_pass": bool(checks) and not verdict.failed(checks, require_guarantee),
           "checks": [{"name": c.name, "passed": c.passed, "applicable": getattr(c, "applicable", True),
                       "verdict": verdict.word(c, require_guarantee),
                       "decides_exit": verdict.decides_exit(c, require_guarantee),
                       "kind": getattr(c, "kind", "observed"), "detail": c.detail, "table": c.table,
                       **getattr(c, "extra", {})} for c in checks or []]}
    path = Path(out) / CHECKS
    atomic_write_text(path, json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")
    return path


def remove_stale(out: str | Path) -> None:
    """Before a run: drop an old summary and checks (so a failing run cannot look complete) and
    temp files."""
    out = Path(out)
    remove_files([out / SUMMARY, out / CHECKS, *out.glob(".*.tmp")])


def remove_files(paths: Iterable[Path]) -> None:
    """Delete the files that exist of paths."""
    for p in paths:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


# ---------------------------------------------------------------------------------------- reading

def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a case CSV as {name: float array}."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            header = f.readline().strip().split(",")
            body = np.loadtxt(f, delimiter=",", ndmin=2)
    except OSError as exc:
        raise ResultsError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except ValueError as exc:
        raise ResultsError(f"{path}: not a results CSV ({exc})") from exc
    if body.size == 0:
        body = body.reshape(0, len(header))
    if body.shape[1] != len(header):
        raise ResultsError(f"{path}: {len(header)} columns in the header, {body.shape[1]} in the rows")
    return {name: body[:, i].copy() for i, name in enumerate(header)}


@dataclass
class Case:
    """One run (one initial error and one beta) of a results folder."""

    name: str
    beta: float
    q_tilde0_deg: list[float]
    h: float
    h_lim: float
    n_steps: int
    T: float
    wall_s: float
    csv: str
    plant_parameters: dict[str, float]
    controller_parameters: dict[str, float]
    q0: list[float]
    q_d0: list[float]
    trajectory: dict[str, Any]
    extrema: dict[str, Any]
    group: str = ""
    folder: Path = field(default_factory=Path)
    extra: dict[str, Any] = field(default_factory=dict)
    _data: dict[str, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def data(self) -> dict[str, np.ndarray]:
        """The recorded columns {name: array} (see COLUMNS), read from the CSV on first use."""
        if self._data is None:
            d = read_csv(self.folder / self.csv)
            missing = [c for c in COLUMNS if c not in d]
            if missing:
                raise ResultsError(f"{self.folder / self.csv}: missing column(s) {', '.join(missing)}")
            self._data = d
        return self._data

    def use_rows(self, rows: np.ndarray) -> None:
        """Take the recorded columns from the rows the run wrote to the CSV (layout COLUMNS)
        instead of reading the file: the same numbers, since every value was written with repr."""
        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != len(COLUMNS):
            raise ResultsError(f"{self.name}: expected rows of {len(COLUMNS)} columns, got shape {rows.shape}")
        self._data = {name: rows[:, i].copy() for i, name in enumerate(COLUMNS)}

    def reference(self):  # noqa: ANN201 (harness.trajectory.Trajectory)
        """The case's desired trajectory, callable ``ref(t) -> (q_d, q_d_dot)`` and vectorised
        ``ref.evaluate(t_array)``: exactly what the master sampled."""
        from harness.system.trajectory import from_description
        return from_description(self.trajectory, self.folder)

    def __getitem__(self, key: str) -> Any:  # summary-style access: case["h"]
        if key in self.extra:
            return self.extra[key]
        return getattr(self, key)


@dataclass
class Results:
    path: Path
    scenario: dict[str, Any]
    cases: list[Case]
    summary: dict[str, Any]

    def case(self, name: str) -> Case:
        for c in self.cases:
            if c.name == name:
                return c
        raise KeyError(f"no case {name!r} in {self.path} (it has {', '.join(c.name for c in self.cases)})")

    def groups(self) -> dict[str, list[Case]]:
        """Cases by initial-error case, each list sorted by beta."""
        out: dict[str, list[Case]] = {}
        for c in self.cases:
            out.setdefault(c.group or c.name, []).append(c)
        return {k: sorted(v, key=lambda c: c.beta) for k, v in out.items()}


def read_results(path: str | Path, recorded: dict[str, np.ndarray] | None = None) -> Results:
    """Read a results folder (or its summary.json); ResultsError if it is not a complete result.
    recorded: the rows of the cases that the caller has just written to their CSVs, by case
    name (Case.use_rows; the others are read from the files)."""
    p = Path(path)
    folder = p.parent if p.name == SUMMARY else p
    spath = folder / SUMMARY
    if not folder.is_dir():
        raise ResultsError(f"{folder}: no such results folder")
    if not spath.is_file():
        raise ResultsError(f"{folder}: no {SUMMARY} (not a results folder, or the run did not finish)")
    try:
        doc = json.loads(spath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsError(f"{spath}: unreadable ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("complete") is not True:
        raise ResultsError(f"{spath}: the run is not complete")
    if not isinstance(doc.get("cases"), list) or not isinstance(doc.get("scenario"), dict):
        raise ResultsError(f"{spath}: no \"scenario\" or \"cases\"")
    cases = []
    for i, c in enumerate(doc["cases"]):
        if not isinstance(c, dict):
            raise ResultsError(f"{spath}: cases[{i}] is not a mapping")
        missing = [k for k in CASE_KEYS if k not in c]
        if missing:
            raise ResultsError(f"{spath}: cases[{i}] lacks {', '.join(missing)}")
        ex = c["extrema"]
        if not isinstance(ex, dict) or any(k not in ex for k in EXTREMA_KEYS):
            raise ResultsError(f"{spath}: cases[{i}].extrema lacks one of {', '.join(EXTREMA_KEYS)}")
        if not (folder / c["csv"]).is_file():
            raise ResultsError(f"{folder / c['csv']}: missing (case {c['name']})")
        known = {k: c[k] for k in CASE_KEYS}
        if known["h_lim"] in ("inf", None):  # no current-loop limit (gamma_I <= R), see _clean
            known["h_lim"] = math.inf
        cases.append(Case(**known, group=c.get("group", ""), folder=folder,
                          extra={k: v for k, v in c.items() if k not in CASE_KEYS and k != "group"}))
    for c in cases:
        if recorded and c.name in recorded and recorded[c.name] is not None:
            c.use_rows(recorded[c.name])
    return Results(path=folder, scenario=doc["scenario"], cases=cases, summary=doc)
