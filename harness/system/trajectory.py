"""The desired trajectory q_d(t), q_d_dot(t) of a scenario (Fig. 3 of the paper).

The paper does not give the trajectory of its Fig. 3. Two kinds are available:

``exponential`` (the default, our choice for Fig. 3)
    q_d(t)     = q_f + (q_d(0) - q_f) (1 + a t) e^(-a t)
    q_d_dot(t) = -(q_d(0) - q_f) a^2 t e^(-a t)

    It starts at rest (q_d_dot(0) = 0, so the arm held at rest is a consistent start), is smooth,
    and converges exponentially to the constant q_f (Corollary 1 needs a converging q_d). It is a
    critically damped second-order step from q_d(0) to q_f; its speed peaks at t = 1/a with
    |q_d_dot| = |q_d(0) - q_f| a / e. Defaults: q_d(0) = [60, -45] deg (Section IV),
    q_f = [80, -25] deg, a = 2 1/s (the move is 95 % done after about 2.4 s of T = 5 s).

``csv``
    A table with a header line and the columns ``t, q_d[1], q_d[2]`` and optionally
    ``q_d_dot[1], q_d_dot[2]`` (comma separated; angles in rad, or in deg with ``"units": "deg"``,
    velocities then in deg/s). ``t`` must start at 0 and increase strictly. Without velocities
    q_d is a cubic spline through the points (``scipy.interpolate.CubicSpline``, boundary
    condition ``spline_bc``: "not-a-knot" by default, or "clamped" / "natural") and q_d_dot its
    derivative; with velocities q_d is the cubic Hermite spline through the points and their
    slopes (so q_d_dot is exactly the given values at the knots). After the last time the last
    q_d is held with q_d_dot = 0.

Every trajectory is sampled by the master at the communication points t_k, like the
measurements (a sampled-data loop). ``describe()`` gives a JSON-able description from which
``from_description`` rebuilds the same trajectory (the results keep a copy of a CSV file).
"""
from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np

DEG = math.pi / 180.0

DEFAULT_EXPONENTIAL = {"type": "exponential", "q_d0_deg": [60.0, -45.0], "q_f_deg": [80.0, -25.0], "a": 2.0}
SPLINE_BCS = ("not-a-knot", "clamped", "natural")


class TrajectoryError(ValueError):
    """A trajectory specification or file that cannot be used (one clear line)."""


class Trajectory:
    """q_d(t) and q_d_dot(t) for t >= 0 (rad, rad/s), vectorised over t."""

    kind = "?"

    @property
    def q_d0(self) -> np.ndarray:
        return self.evaluate(np.zeros(1))[0][0]

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q_d, q_d_dot), each of shape (len(t), 2), for an array of times."""
        raise NotImplementedError

    def evaluate_rows(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q_d, q_d_dot), each of shape (2, len(t)): evaluate() transposed, bitwise (what the C
        kernels read: one row per joint)."""
        qd, qdd = self.evaluate(t)
        return qd.T, qdd.T

    def closed_form(self) -> tuple[float, tuple[float, float], tuple[float, float]] | None:
        """The parameters of a closed form a compiled copy of point() can use; None: there is none
        (point() is evaluate())."""
        return None

    def point(self, t: float) -> tuple[float, float, float, float]:
        """q_d[1], q_d[2], q_d_dot[1], q_d_dot[2] at one time, as Python floats: what a master
        that picks its times one step at a time asks for (harness/coupling/newton.py). A
        subclass may compute it without numpy (within a few ulps of evaluate())."""
        qd, qdd = self.evaluate(np.array([float(t)]))
        return float(qd[0, 0]), float(qd[0, 1]), float(qdd[0, 0]), float(qdd[0, 1])

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(q_d, q_d_dot), each of shape (2,), at one time (what an ODE solver wants)."""
        qd, qdd = self.evaluate(np.array([float(t)]))
        return qd[0], qdd[0]

    def describe(self) -> dict[str, Any]:
        raise NotImplementedError


class ExponentialTrajectory(Trajectory):
    kind = "exponential"
    FORMULA = "q_d(t) = q_f + (q_d(0) - q_f) (1 + a t) exp(-a t)"

    def __init__(self, q_d0: np.ndarray, q_f: np.ndarray, a: float, q_d0_deg: list[float] | None = None,
                 q_f_deg: list[float] | None = None) -> None:
        self._q0 = np.asarray(q_d0, dtype=float).reshape(2)
        self.q_f = np.asarray(q_f, dtype=float).reshape(2)
        self.a = float(a)
        self._deg = ([float(x) for x in q_d0_deg] if q_d0_deg is not None else (self._q0 / DEG).tolist(),
                     [float(x) for x in q_f_deg] if q_f_deg is not None else (self.q_f / DEG).tolist())
        if not (np.all(np.isfinite(self._q0)) and np.all(np.isfinite(self.q_f))):
            raise TrajectoryError("trajectory: q_d0 and q_f must be finite")
        if not (math.isfinite(self.a) and self.a > 0):
            raise TrajectoryError(f"trajectory: a must be a finite number > 0, got {a!r}")
        self._qf = (float(self.q_f[0]), float(self.q_f[1]))
        self._d = (float(self._q0[0] - self.q_f[0]), float(self._q0[1] - self.q_f[1]))

    @property
    def q_d0(self) -> np.ndarray:
        return self._q0.copy()

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.formula(np.asarray(t, dtype=float).reshape(-1, 1), np.exp, self._q0, self.q_f)

    def evaluate_rows(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The formula with t as a row and q_d(0), q_f as columns: the same elementwise operations
        as evaluate(), without broadcasting a (len(t), 1) column against a (2,) row, which numpy
        runs with an inner loop of 2 (about 5x slower)."""
        return self.formula(np.asarray(t, dtype=float).reshape(1, -1), np.exp, self._q0.reshape(2, 1),
                             self.q_f.reshape(2, 1))

    def closed_form(self) -> tuple[float, tuple[float, float], tuple[float, float]]:
        """(a, q_f, d = q_d(0) - q_f) as point() uses them (for a compiled copy of point())."""
        return self.a, self._qf, self._d

    def point(self, t: float) -> tuple[float, float, float, float]:
        """The formula on Python floats with math.exp (a few us where evaluate() takes tens:
        numpy's per-call overhead on two values)."""
        a = self.a
        e = math.exp(-a * t)
        p = (1.0 + a * t) * e
        v = (a * a) * t * e
        d1, d2 = self._d
        return self._qf[0] + d1 * p, self._qf[1] + d2 * p, -d1 * v, -d2 * v

    def symbolic(self, t):  # noqa: ANN001, ANN201 (CasADi expression in, CasADi expressions out)
        """(q_d, q_d_dot) as CasADi expressions of a symbolic t (for the monolithic solve)."""
        import casadi as ca
        return self.formula(t, ca.exp, ca.DM(self._q0), ca.DM(self.q_f))

    def formula(self, t, exp, q0, q_f):  # noqa: ANN001, ANN202
        a = self.a
        e = exp(-a * t)
        d = q0 - q_f
        return q_f + d * ((1.0 + a * t) * e), -d * ((a * a) * t * e)

    def describe(self) -> dict[str, Any]:
        return {"type": "exponential", "formula": self.FORMULA,
                "q_d0": self._q0.tolist(), "q_f": self.q_f.tolist(), "a": self.a,
                "q_d0_deg": self._deg[0], "q_f_deg": self._deg[1]}


class CsvTrajectory(Trajectory):
    kind = "csv"

    def __init__(self, path: str | Path, units: str = "rad", spline_bc: str = "not-a-knot") -> None:
        from scipy.interpolate import CubicHermiteSpline, CubicSpline

        self.path = Path(path)
        self.units = units
        self.spline_bc = spline_bc
        if units not in ("rad", "deg"):
            raise TrajectoryError(f"trajectory: units must be 'rad' or 'deg', got {units!r}")
        if spline_bc not in SPLINE_BCS:
            raise TrajectoryError(f"trajectory: spline_bc must be one of {', '.join(SPLINE_BCS)}, got {spline_bc!r}")
        t, qd, qdd = read_trajectory_csv(self.path)
        scale = DEG if units == "deg" else 1.0
        qd = qd * scale
        self.t_end = float(t[-1])
        self.q_end = qd[-1].copy()
        self.has_velocity = qdd is not None
        if qdd is not None:
            self._spline = CubicHermiteSpline(t, qd, qdd * scale, axis=0)
        else:
            self._spline = CubicSpline(t, qd, axis=0, bc_type=spline_bc)
        self._dspline = self._spline.derivative()
        self.q_end = np.asarray(self._spline(self.t_end), dtype=float).reshape(2)  # continuous hold
        self.sha256 = hashlib.sha256(self.path.read_bytes()).hexdigest()

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float).reshape(-1)
        inside = t <= self.t_end
        tc = np.minimum(t, self.t_end)
        qd = np.asarray(self._spline(tc), dtype=float).reshape(-1, 2)
        qdd = np.asarray(self._dspline(tc), dtype=float).reshape(-1, 2)
        if not inside.all():
            qd[~inside] = self.q_end
            qdd[~inside] = 0.0
        return qd, qdd

    def describe(self, file: str | None = None) -> dict[str, Any]:
        q0 = self.q_d0
        return {"type": "csv", "file": file if file is not None else str(self.path),
                "units": self.units, "spline_bc": self.spline_bc, "has_velocity": self.has_velocity,
                "t_end": self.t_end, "sha256": self.sha256, "q_d0": q0.tolist(),
                "q_d0_deg": (q0 / DEG).tolist(),
                "after_end": "last q_d held, q_d_dot = 0"}


def read_trajectory_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(t, q_d, q_d_dot or None) from a trajectory CSV file; TrajectoryError on any problem."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read the trajectory file ({exc.strerror or exc})") from exc
    except (UnicodeDecodeError, csv.Error) as exc:
        raise TrajectoryError(f"{path}: not a CSV text file ({exc})") from exc
    if not rows:
        raise TrajectoryError(f"{path}: empty trajectory file")
    header = [c.strip() for c in rows[0]]
    need = ["t", "q_d[1]", "q_d[2]"]
    opt = ["q_d_dot[1]", "q_d_dot[2]"]
    unknown = [c for c in header if c not in need + opt]
    if unknown or any(c not in header for c in need) or len(set(header)) != len(header):
        raise TrajectoryError(f"{path}: the header must be t, q_d[1], q_d[2] [, q_d_dot[1], q_d_dot[2]], "
                              f"got {', '.join(header)}")
    has_v = [c in header for c in opt]
    if any(has_v) and not all(has_v):
        raise TrajectoryError(f"{path}: give both q_d_dot[1] and q_d_dot[2] or neither")
    data = []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise TrajectoryError(f"{path}, line {n}: expected {len(header)} values, got {len(r)}")
        try:
            vals = [float(c) for c in r]
        except ValueError as exc:
            raise TrajectoryError(f"{path}, line {n}: not a number ({exc})") from exc
        if not all(math.isfinite(v) for v in vals):
            raise TrajectoryError(f"{path}, line {n}: NaN or infinite value")
        data.append(vals)
    if len(data) < 2:
        raise TrajectoryError(f"{path}: a trajectory needs at least 2 rows of data")
    a = np.array(data)
    col = {c: a[:, i] for i, c in enumerate(header)}
    t = col["t"]
    if t[0] != 0.0:
        raise TrajectoryError(f"{path}: t must start at 0, got {t[0]!r}")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        raise TrajectoryError(f"{path}, line {int(bad[0]) + 3}: t must increase strictly")
    qd = np.column_stack([col["q_d[1]"], col["q_d[2]"]])
    qdd = np.column_stack([col["q_d_dot[1]"], col["q_d_dot[2]"]]) if all(has_v) else None
    return t, qd, qdd


def from_spec(spec: dict[str, Any], base_dir: Path | None = None) -> Trajectory:
    """A trajectory from a scenario's (validated) ``trajectory`` entry."""
    kind = spec.get("type", "exponential")
    if kind == "exponential":
        return ExponentialTrajectory(np.asarray(spec["q_d0_deg"], dtype=float) * DEG,
                                     np.asarray(spec["q_f_deg"], dtype=float) * DEG, spec["a"],
                                     spec["q_d0_deg"], spec["q_f_deg"])
    if kind == "csv":
        p = Path(spec["path"])
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return CsvTrajectory(p, spec.get("units", "rad"), spec.get("spline_bc", "not-a-knot"))
    raise TrajectoryError(f"trajectory: unknown type {kind!r} (exponential or csv)")


def from_description(desc: dict[str, Any], base_dir: Path | None = None) -> Trajectory:
    """Rebuild a trajectory from ``describe()`` output (a results file's copy of it)."""
    kind = desc.get("type")
    if kind == "exponential":
        return ExponentialTrajectory(desc["q_d0"], desc["q_f"], desc["a"], desc.get("q_d0_deg"), desc.get("q_f_deg"))
    if kind == "csv":
        p = Path(desc["file"])
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return CsvTrajectory(p, desc.get("units", "rad"), desc.get("spline_bc", "not-a-knot"))
    raise TrajectoryError(f"trajectory description: unknown type {kind!r}")
