"""Scenario files: every parameter of a co-simulation study, in one JSON (or TOML) file.

The paper's Section IV is ``harness/scenarios/paper.json``, the default. A scenario is a
mapping with these keys (all optional; a missing key takes the value shown, the paper's):

    name         "paper"            used for the default output folder results/<name>
    description  ""                 free text (also "notes")
    T            5.0                horizon in s (> 0)
    betas        [2, 4, 10]         the design parameter beta of each run (> 0, distinct)
    cases        the initial errors: a list of {"name": ..., "q_tilde0_deg": [e1, e2]} or
                 {"name": ..., "q0_deg": [q1, q2]}: q(0) = q_d(0) + q_tilde(0). The paper's:
                 "stated"  [5, 5]  (q(0) = [65, -40] deg, q_d(0) = [60, -45] deg, Section IV text),
                 "caption" [5, -5] (Fig. 4 caption: q(0) = [65, -50] deg),
                 "zero"    [0, 0]  (Fig. 5, Remark 2).
                 Names are letters, digits, '_', '-', '.'; one run per case and beta, named
                 "<case>_beta<beta>".
    trajectory   {"type": "exponential", "q_d0_deg": [60, -45], "q_f_deg": [80, -25], "a": 2}
                 or {"type": "csv", "path": "file.csv" (relative to the scenario file),
                 "units": "rad"|"deg", "spline_bc": "not-a-knot"|"clamped"|"natural"};
                 see harness/system/trajectory.py.
    plant        {}  overrides of plant FMU parameters by name ("m_e": 2.5, "R[1]": 2.0, ...);
                 default: the FMU's start values, the paper's TRUE plant. q0[i] comes from the
                 cases and cannot be set here.
    controller   {}  overrides of controller FMU parameters ("gamma_0": 1.3, "L_hat[1]": ...);
                 default: the FMU's start values, Section IV's design and NOMINAL plant. beta
                 comes from "betas" and u_bar[i] from the plant's u_hold[i]: not settable here.
    tau_dist     [0, 0]  constant disturbance torque on the plant (N m, Remark 3).
    step         {"h": null, "h_fraction": 0.5, "allow_unstable": false, "coupling": "gauss-seidel",
                  "newton_max_factor": 1e6, "newton_max_h": 0.05, "rtol": 1e-3, "atol": 1e-6}
                 coupling: "gauss-seidel" (explicit, the default), "jacobi" (libcosim's scheme) or
                 "newton" (strong coupling, harness/coupling/newton.py: error-controlled macro
                 steps, the local error of q, q_dot, I_P, u_P estimated by an embedded companion and kept
                 below rtol |x| + atol scale_x (rtol, atol in (0, 1); scale_x per signal, see
                 newton.ATOL_SCALE); the macro step is capped at min(newton_max_factor h_lim,
                 newton_max_h s), a safety limit no accuracy depends on; newton_max_h null: no cap);
                 communication step: h in s, or null for h_fraction * h_lim (rounded down so that
                 T/h is an integer); an h above h_lim is refused unless allow_unstable. With
                 "newton", h (any size) is a fixed macro step from the first step on (halved
                 where Newton does not converge, then doubled back), without error control.
    recording    {"max_rows": 10000, "max_dt": 1e-3, "log_per_decade": 100}
                 the CSV keeps every stride-th step, stride = max(1, floor(min(max_dt,
                 T / max_rows) / h)), plus about log_per_decade steps per decade of the step
                 index k, log-spaced (k = 1, 2, ..., so the initial transient, which lives in the
                 first microseconds, is resolved), plus the last step; at most about
                 max_rows + 7 log_per_decade rows. Extrema are taken over every step.
    drive        {}  the drive and the sensors (docs/drive.md); every key optional, absent = ideal:
                 sample_period_s  the drive's sample period: the explicit schemes step at it (a period
                                  above h_lim warns and runs; --coupling newton is refused)
                 u_max_V          the amplifier's voltage limit (the plant's u_max; 0 = none)
                 encoder_bits     encoder counts per turn = 2^encoder_bits (0 = ideal angle)
                 current_noise_A  standard deviation of the current sensor's Gaussian noise
                 noise_seed       its seed (an integer)
                 delay_samples    0 or 1: the controller's output applies one sample late
                 The controller gets the measured q_m, I_m; it limits its own output only when
                 "controller" sets its u_max (then with anti-windup).
    divergence   {"max_abs_I_P": 1e5, "max_abs_u_P": 1e10, "max_abs_q": 100, "scale_factor": 100}
                 runaway limits: the run stops with an error at the first non-finite value or
                 when |u_P| > max(max_abs_u_P, scale_factor |u_P(0)|) V,
                 |I_P| > max(max_abs_I_P, scale_factor (|I_P(0)| + |u_P(0) - u_bar| / (gamma_I + R))) A
                 (the initial current transient is about |u_P(0) - u_bar| / (gamma_I + R)), or
                 |q| > max_abs_q rad. The paper's runs stay 200 times below these limits.

Any other key, a value of the wrong type, NaN or infinity is an error (ScenarioError, one line
naming the file and the key).
"""
from __future__ import annotations

import copy
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harness import coupling
from harness.coupling import newton
from harness.system.trajectory import DEFAULT_EXPONENTIAL, SPLINE_BCS

PAPER_SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper.json"

DEFAULTS: dict[str, Any] = {
    "name": "paper",
    "description": "",
    "notes": "",
    "T": 5.0,
    "betas": [2.0, 4.0, 10.0],
    "cases": [
        {"name": "stated", "q_tilde0_deg": [5.0, 5.0]},
        {"name": "caption", "q_tilde0_deg": [5.0, -5.0]},
        {"name": "zero", "q_tilde0_deg": [0.0, 0.0]},
    ],
    "trajectory": dict(DEFAULT_EXPONENTIAL),
    "plant": {},
    "controller": {},
    "tau_dist": [0.0, 0.0],
    "step": {"h": None, "h_fraction": 0.5, "allow_unstable": False, "coupling": "gauss-seidel",
             "newton_max_factor": newton.MAX_FACTOR, "newton_max_h": newton.MAX_H,
             "rtol": newton.RTOL, "atol": newton.ATOL},
    "recording": {"max_rows": 10000, "max_dt": 1e-3, "log_per_decade": 100},
    "divergence": {"max_abs_I_P": 1e5, "max_abs_u_P": 1e10, "max_abs_q": 100.0, "scale_factor": 100.0},
    "drive": {},
}

# the drive's keys: the FMU parameter each sets ((fmu, name)) and its check
DRIVE_KEYS: dict[str, tuple[str, str]] = {
    "sample_period_s": ("", ""),                       # the master's step, no FMU parameter
    "u_max_V": ("plant", "u_max"),
    "encoder_bits": ("plant", "encoder_bits"),
    "current_noise_A": ("plant", "current_noise"),
    "noise_seed": ("plant", "noise_seed"),
    "delay_samples": ("controller", "delay_samples"),
}
MAX_ENCODER_BITS = 52

RESERVED_PLANT = {"q0[1]": "the cases", "q0[2]": "the cases", "u_max": "drive.u_max_V",
                  "encoder_bits": "drive.encoder_bits", "current_noise": "drive.current_noise_A",
                  "noise_seed": "drive.noise_seed"}
RESERVED_CONTROLLER = {"beta": "\"betas\"", "u_bar[1]": "the plant's u_hold[1]",
                       "u_bar[2]": "the plant's u_hold[2]", "delay_samples": "drive.delay_samples"}
NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
MAX_T = 1e4


class ScenarioError(ValueError):
    """A scenario that cannot be run (one clear line)."""


def _where(src: str, key: str) -> str:
    return f"{src}: {key}" if key else src


def _number(v: Any, src: str, key: str, *, positive: bool = False, nonneg: bool = False,
            integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{_where(src, key)}: expected a number, got {json.dumps(v) if _jsonable(v) else repr(v)}")
    if not math.isfinite(v):
        raise ScenarioError(f"{_where(src, key)}: must be finite, got {v!r}")
    if integer and (not isinstance(v, int) and not float(v).is_integer()):
        raise ScenarioError(f"{_where(src, key)}: expected an integer, got {v!r}")
    if positive and not v > 0:
        raise ScenarioError(f"{_where(src, key)}: must be > 0, got {v!r}")
    if nonneg and not v >= 0:
        raise ScenarioError(f"{_where(src, key)}: must be >= 0, got {v!r}")
    return int(v) if integer else float(v)


def _jsonable(v: Any) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def _vector(v: Any, src: str, key: str, n: int = 2) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(f"{_where(src, key)}: expected a list of {n} numbers, got "
                            f"{json.dumps(v) if _jsonable(v) else repr(v)}")
    return [_number(x, src, f"{key}[{i}]") for i, x in enumerate(v)]


def _string(v: Any, src: str, key: str) -> str:
    if not isinstance(v, str):
        raise ScenarioError(f"{_where(src, key)}: expected a string, got {json.dumps(v) if _jsonable(v) else repr(v)}")
    return v


def _bool(v: Any, src: str, key: str) -> bool:
    if not isinstance(v, bool):
        raise ScenarioError(f"{_where(src, key)}: expected true or false, got {json.dumps(v) if _jsonable(v) else repr(v)}")
    return v


def _mapping(v: Any, src: str, key: str, allowed: set[str] | None = None) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ScenarioError(f"{_where(src, key)}: expected a mapping (JSON object), got "
                            f"{json.dumps(v) if _jsonable(v) else repr(v)}")
    if allowed is not None:
        for k in v:
            if k not in allowed:
                raise ScenarioError(f"{_where(src, key + '.' + str(k) if key else str(k))}: unknown key "
                                    f"(allowed: {', '.join(sorted(allowed))})")
    return v


def normalise(raw: Any, src: str = "scenario", base_dir: Path | None = None) -> dict[str, Any]:
    """Validate a scenario mapping and fill in the defaults; ScenarioError on the first problem."""
    raw = _mapping(raw, src, "", set(DEFAULTS))
    out = copy.deepcopy(DEFAULTS)
    if "name" in raw:
        out["name"] = _string(raw["name"], src, "name")
        if not NAME_RE.match(out["name"]):
            raise ScenarioError(f"{src}: name: use letters, digits, '_', '-', '.' only, got {out['name']!r}")
    for k in ("description", "notes"):
        if k in raw:
            out[k] = _string(raw[k], src, k)
    if "T" in raw:
        out["T"] = _number(raw["T"], src, "T", positive=True)
        if out["T"] > MAX_T:
            raise ScenarioError(f"{src}: T: at most {MAX_T:g} s, got {out['T']!r}")
    if "betas" in raw:
        b = raw["betas"]
        if not isinstance(b, list) or not b:
            raise ScenarioError(f"{src}: betas: expected a non-empty list of numbers, got "
                                f"{json.dumps(b) if _jsonable(b) else repr(b)}")
        out["betas"] = [_number(x, src, f"betas[{i}]", positive=True) for i, x in enumerate(b)]
    if len(set(out["betas"])) != len(out["betas"]):
        raise ScenarioError(f"{src}: betas: each beta once, got {out['betas']}")
    if "cases" in raw:
        cs = raw["cases"]
        if not isinstance(cs, list) or not cs:
            raise ScenarioError(f"{src}: cases: expected a non-empty list of cases")
        cases = []
        for i, c in enumerate(cs):
            key = f"cases[{i}]"
            c = _mapping(c, src, key, {"name", "q_tilde0_deg", "q0_deg", "description"})
            if "name" not in c:
                raise ScenarioError(f"{src}: {key}: missing \"name\"")
            name = _string(c["name"], src, key + ".name")
            if not NAME_RE.match(name):
                raise ScenarioError(f"{src}: {key}.name: use letters, digits, '_', '-', '.' only, got {name!r}")
            if ("q_tilde0_deg" in c) == ("q0_deg" in c):
                raise ScenarioError(f"{src}: {key}: give exactly one of q_tilde0_deg and q0_deg")
            case: dict[str, Any] = {"name": name}
            if "q_tilde0_deg" in c:
                case["q_tilde0_deg"] = _vector(c["q_tilde0_deg"], src, key + ".q_tilde0_deg")
            else:
                case["q0_deg"] = _vector(c["q0_deg"], src, key + ".q0_deg")
            if "description" in c:
                case["description"] = _string(c["description"], src, key + ".description")
            cases.append(case)
        names = [c["name"] for c in cases]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ScenarioError(f"{src}: cases: the name {dup[0]!r} is used twice")
        out["cases"] = cases
    if "trajectory" in raw:
        tr = _mapping(raw["trajectory"], src, "trajectory")
        kind = tr.get("type", "exponential")
        if kind == "exponential":
            _mapping(tr, src, "trajectory", {"type", "q_d0_deg", "q_f_deg", "a"})
            t = dict(DEFAULT_EXPONENTIAL)
            for k in ("q_d0_deg", "q_f_deg"):
                if k in tr:
                    t[k] = _vector(tr[k], src, f"trajectory.{k}")
            if "a" in tr:
                t["a"] = _number(tr["a"], src, "trajectory.a", positive=True)
        elif kind == "csv":
            _mapping(tr, src, "trajectory", {"type", "path", "units", "spline_bc"})
            if "path" not in tr:
                raise ScenarioError(f"{src}: trajectory: a csv trajectory needs \"path\"")
            p = Path(_string(tr["path"], src, "trajectory.path"))
            if not p.is_absolute() and base_dir is not None:
                p = base_dir / p
            units = _string(tr.get("units", "rad"), src, "trajectory.units")
            if units not in ("rad", "deg"):
                raise ScenarioError(f"{src}: trajectory.units: 'rad' or 'deg', got {units!r}")
            bc = _string(tr.get("spline_bc", "not-a-knot"), src, "trajectory.spline_bc")
            if bc not in SPLINE_BCS:
                raise ScenarioError(f"{src}: trajectory.spline_bc: one of {', '.join(SPLINE_BCS)}, got {bc!r}")
            t = {"type": "csv", "path": str(p.resolve()), "units": units, "spline_bc": bc}
        else:
            raise ScenarioError(f"{src}: trajectory.type: 'exponential' or 'csv', got "
                                f"{json.dumps(kind) if _jsonable(kind) else repr(kind)}")
        out["trajectory"] = t
    for part, reserved in (("plant", RESERVED_PLANT), ("controller", RESERVED_CONTROLLER)):
        if part in raw:
            m = _mapping(raw[part], src, part)
            vals = {}
            for k, v in m.items():
                if k in reserved:
                    raise ScenarioError(f"{src}: {part}.{k}: cannot be set here, it comes from {reserved[k]}")
                vals[k] = _number(v, src, f"{part}.{k}")
            out[part] = vals
    if "tau_dist" in raw:
        out["tau_dist"] = _vector(raw["tau_dist"], src, "tau_dist")
    if "step" in raw:
        st = _mapping(raw["step"], src, "step", set(DEFAULTS["step"]))
        if "h" in st:
            out["step"]["h"] = None if st["h"] is None else _number(st["h"], src, "step.h", positive=True)
        if "h_fraction" in st:
            out["step"]["h_fraction"] = _number(st["h_fraction"], src, "step.h_fraction", positive=True)
        if "allow_unstable" in st:
            out["step"]["allow_unstable"] = _bool(st["allow_unstable"], src, "step.allow_unstable")
        if "coupling" in st:
            out["step"]["coupling"] = _coupling(st["coupling"], src, "step.coupling")
        if "newton_max_factor" in st:
            out["step"]["newton_max_factor"] = _number(st["newton_max_factor"], src, "step.newton_max_factor",
                                                       positive=True)
        if "newton_max_h" in st:
            out["step"]["newton_max_h"] = None if st["newton_max_h"] is None else \
                _number(st["newton_max_h"], src, "step.newton_max_h", positive=True)
        for k in ("rtol", "atol"):
            if k in st:
                out["step"][k] = _tolerance(st[k], src, f"step.{k}")
    if "recording" in raw:
        rc = _mapping(raw["recording"], src, "recording", set(DEFAULTS["recording"]))
        if "max_rows" in rc:
            out["recording"]["max_rows"] = _number(rc["max_rows"], src, "recording.max_rows", integer=True,
                                                   positive=True)
            if out["recording"]["max_rows"] < 2:
                raise ScenarioError(f"{src}: recording.max_rows: at least 2")
        if "max_dt" in rc:
            out["recording"]["max_dt"] = _number(rc["max_dt"], src, "recording.max_dt", positive=True)
        if "log_per_decade" in rc:
            out["recording"]["log_per_decade"] = _number(rc["log_per_decade"], src, "recording.log_per_decade",
                                                         integer=True, nonneg=True)
    if "divergence" in raw:
        dv = _mapping(raw["divergence"], src, "divergence", set(DEFAULTS["divergence"]))
        for k, v in dv.items():
            out["divergence"][k] = _number(v, src, f"divergence.{k}", positive=True)
    if "drive" in raw:
        out["drive"] = normalise_drive(raw["drive"], src, "drive")
    check_step(out, src)
    return out


def normalise_drive(raw: Any, src: str, key: str) -> dict[str, Any]:
    """The drive table checked (DRIVE_KEYS): numbers in range, counts as integers."""
    dr = _mapping(raw, src, key, set(DRIVE_KEYS))
    out: dict[str, Any] = {}
    for k, v in dr.items():
        where = f"{key}.{k}"
        if k == "sample_period_s":
            out[k] = _number(v, src, where, positive=True)
        elif k in ("encoder_bits", "noise_seed", "delay_samples"):
            out[k] = _number(v, src, where, integer=True, nonneg=True)
        else:
            out[k] = _number(v, src, where, nonneg=True)
    if out.get("encoder_bits", 0) > MAX_ENCODER_BITS:
        raise ScenarioError(f"{src}: {key}.encoder_bits: at most {MAX_ENCODER_BITS}, got {out['encoder_bits']}")
    if out.get("delay_samples", 0) > 1:
        raise ScenarioError(f"{src}: {key}.delay_samples: 0 or 1, got {out['delay_samples']}")
    if out.get("noise_seed", 0) > 2 ** 53:
        raise ScenarioError(f"{src}: {key}.noise_seed: at most 2^53, got {out['noise_seed']}")
    return out


def drive_parameters(drive: dict[str, Any]) -> tuple[dict[str, float], dict[str, float]]:
    """The FMU parameters a drive table sets: (plant's, controller's)."""
    out: dict[str, dict[str, float]] = {"plant": {}, "controller": {}}
    for k, v in drive.items():
        fmu, name = DRIVE_KEYS[k]
        if fmu:
            out[fmu][name] = float(v)
    return out["plant"], out["controller"]


def _tolerance(v: Any, src: str, what: str) -> float:
    x = _number(v, src, what, positive=True)
    if x >= 1.0:
        raise ScenarioError(f"{src}: {what}: expected a tolerance below 1, got {v!r}")
    return x


def _coupling(v: Any, src: str, what: str) -> str:
    if not isinstance(v, str) or v not in coupling.NAMES:
        raise ScenarioError(f"{src}: {what}: expected one of {', '.join(coupling.NAMES)}, got {v!r}")
    return v


def check_step(d: dict[str, Any], src: str) -> None:
    st = d["step"]
    if st["h_fraction"] > 1.0 and not st["allow_unstable"]:
        raise ScenarioError(f"{src}: step.h_fraction = {st['h_fraction']:g} > 1 puts h above h_lim: "
                            f"refused without allow_unstable (--allow-unstable-step)")
    if st["h"] is not None and st["h"] > d["T"]:
        raise ScenarioError(f"{src}: step.h = {st['h']:g} s is longer than T = {d['T']:g} s")
    period = d.get("drive", {}).get("sample_period_s")
    if period is not None:
        if st["h"] is not None and st["h"] != period:
            raise ScenarioError(f"{src}: step.h = {st['h']:g} s and drive.sample_period_s = {period:g} s: "
                                f"a sampled drive steps at its own period (give one of them)")
        if period > d["T"]:
            raise ScenarioError(f"{src}: drive.sample_period_s = {period:g} s is longer than T = {d['T']:g} s")
        refuse_sampled(st["coupling"], src)


def refuse_sampled(scheme: str, src: str) -> None:
    """A sampled drive runs with a fixed-step (explicit) coupling: that is the loop it models."""
    if not coupling.scheme(scheme).fixed_steps:
        raise ScenarioError(f"{src}: --coupling {scheme} with drive.sample_period_s: a sampled drive is the "
                            f"explicit coupling's loop exactly (one step per sample); use --coupling gauss-seidel")


@dataclass
class Scenario:
    """A validated scenario: ``data`` is the full mapping (defaults filled in)."""

    data: dict[str, Any]
    source: str = "scenario"
    base_dir: Path | None = None

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def T(self) -> float:
        return self.data["T"]

    @property
    def betas(self) -> list[float]:
        return self.data["betas"]

    @property
    def cases(self) -> list[dict[str, Any]]:
        return self.data["cases"]

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self.data)

    def with_overrides(self, *, T: float | None = None, betas: list[float] | None = None,
                       cases: list[str] | None = None, h: float | None = None,
                       h_fraction: float | None = None, allow_unstable: bool | None = None,
                       coupling: str | None = None, rtol: float | None = None,
                       atol: float | None = None) -> "Scenario":
        """The scenario with command-line overrides applied (validated like the file)."""
        d = copy.deepcopy(self.data)
        src = "command line"
        if coupling is not None:
            d["step"]["coupling"] = _coupling(coupling, src, "--coupling")
        if T is not None:
            d["T"] = _number(T, src, "--T", positive=True)
            if d["T"] > MAX_T:
                raise ScenarioError(f"{src}: --T: at most {MAX_T:g} s, got {T!r}")
        if betas is not None:
            if not betas:
                raise ScenarioError(f"{src}: --betas: give at least one beta")
            d["betas"] = [_number(b, src, "--betas", positive=True) for b in betas]
            if len(set(d["betas"])) != len(d["betas"]):
                raise ScenarioError(f"{src}: --betas: each beta once, got {d['betas']}")
        if cases is not None:
            if not cases:
                raise ScenarioError(f"{src}: --cases: give at least one case name")
            known = [c["name"] for c in d["cases"]]
            for c in cases:
                if c not in known:
                    raise ScenarioError(f"{src}: --cases: no case {c!r} in the scenario (it has {', '.join(known)})")
            d["cases"] = [c for c in d["cases"] if c["name"] in cases]
        if h is not None:
            d["step"]["h"] = _number(h, src, "--h", positive=True)
        if h_fraction is not None:
            d["step"]["h_fraction"] = _number(h_fraction, src, "--h-fraction", positive=True)
            d["step"]["h"] = None if h is None else d["step"]["h"]
        if allow_unstable is not None:
            d["step"]["allow_unstable"] = bool(allow_unstable)
        if rtol is not None:
            d["step"]["rtol"] = _tolerance(rtol, src, "--rtol")
        if atol is not None:
            d["step"]["atol"] = _tolerance(atol, src, "--atol")
        check_step(d, src)
        return Scenario(d, self.source, self.base_dir)


def parse_text(text: str, src: str, toml: bool = False) -> Any:
    if toml:
        import tomllib
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{src}: not valid TOML ({exc})") from exc

    def no_constants(c: str) -> float:
        raise ScenarioError(f"{src}: {c} is not a number (write a finite value)")
    try:
        return json.loads(text, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{src}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario file (the paper's by default)."""
    p = Path(path) if path is not None else PAPER_SCENARIO
    src = str(p)
    if not p.is_file():
        raise ScenarioError(f"{src}: no such scenario file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: cannot read it ({exc})") from exc
    raw = parse_text(text, src, toml=p.suffix.lower() == ".toml")
    return Scenario(normalise(raw, src, p.resolve().parent), src, p.resolve().parent)


def from_dict(raw: dict[str, Any], src: str = "scenario", base_dir: Path | None = None) -> Scenario:
    return Scenario(normalise(raw, src, base_dir), src, base_dir)


def case_name(group: str, beta: float) -> str:
    """"caption_beta2"; the full repr where :g would round (so that two betas never share a name)."""
    short = f"{beta:g}"
    return f"{group}_beta{short if float(short) == beta else repr(float(beta))}"
