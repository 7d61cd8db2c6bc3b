"""A campaign's spec (TOML or JSON): the base scenario, the uncertainty box, the sample set.

    base = "paper"          # or a scenario file (relative to the spec): trajectory, T, design, true plant
    samples = 1000          # >= 1
    seed = 7                # the sample set is a pure function of the spec and the seed
    method = "sobol"        # sobol | lhs | random (scipy.stats.qmc; random: numpy's default_rng)
    betas = [2, 10]         # every sample runs at every beta
    T = 5.0                 # optional: override the base scenario's horizon
    coupling = "newton"     # optional (default newton; --coupling overrides)
    [plant]                 # uncertain true-plant parameters (plant FMU parameter names)
    m_e = { uniform = [1.0, 3.0] }
    "R[1]" = { relative = 0.2 }     # uniform within +-20 % of the base value
    [controller]            # the same for controller parameters (design uncertainty), optional
    design = "gains.json"   # optional: a design's gains (python -m harness design -o), fixed in
                            # the base scenario (relative to the spec; a sampled key overrides)
    [case]
    q_tilde0_deg = { uniform = [[-5, -5], [5, 5]] }   # or a fixed [e1, e2] (default [0, 0])
    [drive]                 # optional: the drive's keys (scenario "drive", docs/drive.md), each
    u_max_V = { uniform = [24, 300] }   # sampled, or a fixed value; the counts (encoder_bits,
    sample_period_s = 5e-5              # noise_seed, delay_samples) are rounded to integers
                                        # (a sample_period_s needs coupling = "gauss-seidel")
    [analysis]              # optional
    bound = false           # per sample: eps_q, V(0) and delta of (40) for every beta (~1 s a sample)
    theorem2 = false        # per sample: Theorem 2's hypotheses (35)-(38) (~2 s a sample)
    worst = 3               # the worst runs re-run and drawn (their bound and hypotheses always computed)
    [worst_case]            # optional: the search of the box after the samples
    metric = "q_tilde_T_deg"     # ||q_tilde(T)|| (default), or max_q_tilde_deg, peak_u_P_V, peak_I_P_A
    starts = 2              # local searches (Nelder-Mead), from the worst samples
    max_evals = 40          # co-simulations per search (0: no search)

Every sampled quantity is one column of samples.csv: ``plant.m_e``, ``plant.R[1]``,
``case.q_tilde0_deg[1]``, ``drive.u_max_V``... A unit-cube point u (one coordinate per column, in that order) maps
to lo + u (hi - lo). Any problem is a CampaignError (one line, exit 2) before anything runs.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness.execution import scenario as scen_mod

METHODS = ("sobol", "lhs", "random")
METRICS = ("max_q_tilde_deg", "q_tilde_T_deg", "peak_u_P_V", "peak_I_P_A")
TOP_KEYS = {"base", "samples", "seed", "method", "betas", "T", "coupling", "plant", "controller", "case",
            "drive", "analysis", "worst_case"}
DRIVE_COUNTS = ("encoder_bits", "noise_seed", "delay_samples")   # sampled as reals, run rounded
ANALYSIS = {"bound": False, "theorem2": False, "worst": 3}
# the search's default objective: the error at the horizon. Not max ||q_tilde||: that is
# ||q_tilde(0)|| whenever the initial error dominates, so its search only finds the corner of
# the largest initial error, whatever the plant does after it.
WORST_CASE = {"metric": "q_tilde_T_deg", "starts": 2, "max_evals": 40}
MAX_SAMPLES = 10_000_000
DESIGN_KEY = "design"   # [controller] design = "gains.json"


def example(samples: int = 1000, T: float | None = None) -> str:
    """The example spec as TOML (payload m_e, R[1] +-20 %, q_tilde(0) in a box, betas 2
    and 10), with another sample count and horizon: what the benchmark and the tests run."""
    horizon = "" if T is None else f"T = {T!r}\n"
    return (f'base = "paper"\nsamples = {samples}\nseed = 7\nmethod = "sobol"\nbetas = [2, 10]\n{horizon}'
            '[plant]\nm_e = { uniform = [1.0, 3.0] }\n"R[1]" = { relative = 0.2 }\n'
            '[case]\nq_tilde0_deg = { uniform = [[-5, -5], [5, 5]] }\n')


class CampaignError(ValueError):
    """A campaign that cannot run (one clear line; exit 2)."""


@dataclass(frozen=True)
class Dim:
    """One sampled coordinate: its column name, the scenario part and key, its range."""

    column: str
    part: str          # "plant", "controller", "case" or "drive"
    key: str           # the FMU parameter or "q_tilde0_deg"
    index: int | None  # the vector component (0-based) or None
    lo: float
    hi: float


@dataclass
class Spec:
    raw: dict[str, Any]            # the spec as read, normalised (the hash is of this)
    base: dict[str, Any]           # the base scenario's full mapping (T and coupling applied)
    base_dir: str | None
    samples: int
    seed: int
    method: str
    betas: list[float]
    coupling: str
    dims: list[Dim]
    fixed_case: list[float]        # q_tilde0_deg when not sampled
    analysis: dict[str, Any] = field(default_factory=lambda: dict(ANALYSIS))
    worst_case: dict[str, Any] = field(default_factory=lambda: dict(WORST_CASE))

    @property
    def columns(self) -> list[str]:
        return [d.column for d in self.dims]

    def digest(self) -> str:
        """sha256 of everything that decides the runs' numbers (the spec, the base scenario)."""
        doc = {"spec": self.raw, "base": self.base, "coupling": self.coupling}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def unit_points(self) -> np.ndarray:
        """(samples, dims) points of the unit cube: a pure function of method, seed, samples."""
        d = max(1, len(self.dims))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Sobol's balance warning for n not a power of 2
            from scipy.stats import qmc
            if self.method == "sobol":
                u = qmc.Sobol(d, scramble=True, rng=self.seed).random(self.samples)
            elif self.method == "lhs":
                u = qmc.LatinHypercube(d, rng=self.seed).random(self.samples)
            else:
                u = np.random.default_rng(self.seed).random((self.samples, d))
        return u[:, :len(self.dims)]

    def values(self, u: np.ndarray) -> list[float]:
        """A unit-cube point to the sampled values (one per column; a drive's counts rounded: the value run)."""
        out = [float(dm.lo + float(x) * (dm.hi - dm.lo)) for dm, x in zip(self.dims, u)]
        return [float(round(v)) if dm.part == "drive" and dm.key in DRIVE_COUNTS else v for dm, v in zip(self.dims, out)]

    def sample_values(self) -> list[list[float]]:
        return [self.values(u) for u in self.unit_points()]

    def scenario(self, values: list[float], beta: float, name: str = "campaign") -> dict[str, Any]:
        """The scenario mapping of one run: the base with the sampled overrides and one beta."""
        d = copy.deepcopy(self.base)
        qt0 = list(self.fixed_case)
        for dm, v in zip(self.dims, values):
            if dm.part == "case":
                qt0[dm.index or 0] = v
            elif dm.part == "drive":
                d["drive"][dm.key] = int(v) if dm.key in DRIVE_COUNTS else v
            else:
                d[dm.part][dm.key] = v
        d["name"] = name
        d["betas"] = [float(beta)]
        d["cases"] = [{"name": "sample", "q_tilde0_deg": qt0}]
        d["step"]["coupling"] = self.coupling
        return d


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CampaignError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _int(v: Any, where: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise CampaignError(f"{where}: expected an integer, got {v!r}")
    if v < lo:
        raise CampaignError(f"{where}: must be >= {lo}, got {v}")
    return v


def read(path: str | Path) -> tuple[dict[str, Any], Path]:
    p = Path(path)
    if not p.is_file():
        raise CampaignError(f"{p}: no such campaign spec")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{p}: cannot read it ({exc})") from None
    try:
        raw = scen_mod.parse_text(text, str(p), toml=p.suffix.lower() == ".toml")
    except scen_mod.ScenarioError as exc:
        raise CampaignError(str(exc)) from None
    if not isinstance(raw, dict):
        raise CampaignError(f"{p}: expected a table (JSON object)")
    return raw, p.resolve().parent


def parse(raw: dict[str, Any], src: str, base_dir: Path | None, params: dict[str, dict[str, dict[str, float]]],
          coupling: str | None = None) -> Spec:
    """Validate a spec against the FMUs' parameters: params[part][name] = {start, min, max}."""
    for k in raw:
        if k not in TOP_KEYS:
            raise CampaignError(f"{src}: {k}: unknown key (allowed: {', '.join(sorted(TOP_KEYS))})")
    raw = copy.deepcopy(raw)
    base_name = raw.get("base", "paper")
    if not isinstance(base_name, str):
        raise CampaignError(f"{src}: base: expected \"paper\" or a scenario file, got {base_name!r}")
    try:
        if base_name == "paper":
            base = scen_mod.load_scenario(None)
        else:
            bp = Path(base_name)
            base = scen_mod.load_scenario(bp if bp.is_absolute() or base_dir is None else base_dir / bp)
        T = raw.get("T")
        base = base.with_overrides(T=None if T is None else _num(T, f"{src}: T"))
    except scen_mod.ScenarioError as exc:
        raise CampaignError(str(exc)) from None
    if "samples" not in raw:
        raise CampaignError(f"{src}: samples: missing (the number of samples, >= 1)")
    samples = _int(raw["samples"], f"{src}: samples", 1)
    if samples > MAX_SAMPLES:
        raise CampaignError(f"{src}: samples: at most {MAX_SAMPLES}, got {samples}")
    seed = _int(raw.get("seed", 0), f"{src}: seed", 0)
    method = raw.get("method", "sobol")
    if method not in METHODS:
        raise CampaignError(f"{src}: method: one of {', '.join(METHODS)}, got {method!r}")
    betas_raw = raw.get("betas", base.betas)
    if not isinstance(betas_raw, list) or not betas_raw:
        raise CampaignError(f"{src}: betas: expected a non-empty list of numbers")
    betas = [_num(b, f"{src}: betas[{i}]") for i, b in enumerate(betas_raw)]
    if any(b <= 0 for b in betas) or len(set(betas)) != len(betas):
        raise CampaignError(f"{src}: betas: positive and distinct, got {betas}")
    from harness import coupling as registry
    name = coupling or raw.get("coupling", "newton")
    if name not in registry.NAMES:
        raise CampaignError(f"{src}: coupling: one of {', '.join(registry.NAMES)}, got {name!r}")
    dims: list[Dim] = []
    designed = _design_file(raw.get("controller", {}), src, base_dir, params["controller"])
    for part in ("plant", "controller"):
        table = raw.get(part, {})
        if not isinstance(table, dict):
            raise CampaignError(f"{src}: [{part}]: expected a table")
        reserved = scen_mod.RESERVED_PLANT if part == "plant" else scen_mod.RESERVED_CONTROLLER
        for key, dist in table.items():
            if part == "controller" and key == DESIGN_KEY:
                continue
            where = f"{src}: {part}.{key}"
            if key in reserved:
                raise CampaignError(f"{where}: cannot be sampled here, it comes from {reserved[key]}")
            if key not in params[part]:
                raise CampaignError(f"{where}: the {part} FMU has no such parameter")
            info = params[part][key]
            base_v = float(designed.get(key, base.data[part].get(key, info["start"])) if part == "controller"
                           else base.data[part].get(key, info["start"]))
            lo, hi = _range(dist, where, base_v)
            if lo < info["min"] or hi > info["max"]:
                raise CampaignError(f"{where}: [{lo:g}, {hi:g}] is outside the FMU's allowed range "
                                    f"[{info['min']:g}, {info['max']:g}]")
            dims.append(Dim(f"{part}.{key}", part, key, None, lo, hi))
    case = raw.get("case", {})
    if not isinstance(case, dict):
        raise CampaignError(f"{src}: [case]: expected a table")
    fixed = [0.0, 0.0]
    for key, dist in case.items():
        where = f"{src}: case.{key}"
        if key != "q_tilde0_deg":
            raise CampaignError(f"{where}: unknown key (allowed: q_tilde0_deg)")
        if isinstance(dist, list):
            if len(dist) != 2:
                raise CampaignError(f"{where}: expected [e1, e2] or {{ uniform = [[lo1, lo2], [hi1, hi2]] }}")
            fixed = [_num(x, where) for x in dist]
            continue
        if not isinstance(dist, dict) or set(dist) != {"uniform"}:
            raise CampaignError(f"{where}: expected {{ uniform = [[lo1, lo2], [hi1, hi2]] }}")
        u = dist["uniform"]
        if not (isinstance(u, list) and len(u) == 2 and all(isinstance(x, list) and len(x) == 2 for x in u)):
            raise CampaignError(f"{where}.uniform: expected [[lo1, lo2], [hi1, hi2]], got {u!r}")
        for i in range(2):
            lo, hi = _num(u[0][i], where), _num(u[1][i], where)
            if lo > hi:
                raise CampaignError(f"{where}.uniform: lower {lo:g} > upper {hi:g} in component {i + 1}")
            if max(abs(lo), abs(hi)) > 180:
                raise CampaignError(f"{where}.uniform: initial errors within +-180 deg, got [{lo:g}, {hi:g}]")
            dims.append(Dim(f"case.q_tilde0_deg[{i + 1}]", "case", key, i, lo, hi))
    base_d = base.to_dict()
    base_d["controller"] = {**base_d["controller"], **designed}
    dims += _drive(raw.get("drive", {}), src, base_d, name)
    analysis = _table(raw.get("analysis", {}), ANALYSIS, f"{src}: analysis")
    worst_case = _table(raw.get("worst_case", {}), WORST_CASE, f"{src}: worst_case")
    if worst_case["metric"] not in METRICS:
        raise CampaignError(f"{src}: worst_case.metric: one of {', '.join(METRICS)}, got {worst_case['metric']!r}")
    for k in ("starts", "max_evals"):
        _int(worst_case[k], f"{src}: worst_case.{k}", 0)
    _int(analysis["worst"], f"{src}: analysis.worst", 0)
    norm = {**raw, "base": base_name, "samples": samples, "seed": seed, "method": method, "betas": betas,
            "analysis": analysis, "worst_case": worst_case}
    norm.pop("coupling", None)
    return Spec(norm, base_d, str(base.base_dir) if base.base_dir else None, samples, seed, method,
                betas, name, dims, fixed, analysis, worst_case)


def _design_file(table: Any, src: str, base_dir: Path | None, params: dict[str, dict[str, float]]) -> dict[str, float]:
    """[controller] design = "gains.json": the gains of a design file (a scenario's controller
    table, as `python -m harness design -o` writes it), checked against the controller FMU."""
    if not isinstance(table, dict) or DESIGN_KEY not in table:
        return {}
    where = f"{src}: controller.{DESIGN_KEY}"
    name = table[DESIGN_KEY]
    if not isinstance(name, str):
        raise CampaignError(f"{where}: expected the path of a gains file, got {name!r}")
    p = Path(name)
    p = p if p.is_absolute() or base_dir is None else base_dir / p
    try:
        gains = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CampaignError(f"{where}: {p}: not a readable gains file ({exc})") from None
    if not isinstance(gains, dict):
        raise CampaignError(f"{where}: {p}: expected a JSON object of controller parameter -> number")
    out: dict[str, float] = {}
    for key, v in gains.items():
        if key in scen_mod.RESERVED_CONTROLLER:
            raise CampaignError(f"{where}: {p}: {key} cannot be set here, it comes from "
                                f"{scen_mod.RESERVED_CONTROLLER[key]}")
        if key not in params:
            raise CampaignError(f"{where}: {p}: {key}: the controller FMU has no such parameter")
        x = _num(v, f"{where}: {p}: {key}")
        if not params[key]["min"] <= x <= params[key]["max"]:
            raise CampaignError(f"{where}: {p}: {key} = {x:g} is outside the FMU's allowed range "
                                f"[{params[key]['min']:g}, {params[key]['max']:g}]")
        out[key] = x
    return out


def _drive(table: Any, src: str, base: dict[str, Any], coupling: str) -> list[Dim]:
    """The [drive] table: fixed values into the base scenario's drive, ranges as dimensions;
    every value the runs can take is checked as a scenario's drive table."""
    if not isinstance(table, dict):
        raise CampaignError(f"{src}: [drive]: expected a table")
    dims: list[Dim] = []
    drive = dict(base.get("drive", {}))
    ends: list[dict[str, Any]] = [{}, {}]
    for key, dist in table.items():
        where = f"{src}: drive.{key}"
        if key not in scen_mod.DRIVE_KEYS:
            raise CampaignError(f"{where}: unknown key (allowed: {', '.join(sorted(scen_mod.DRIVE_KEYS))})")
        if isinstance(dist, dict):
            lo, hi = _range(dist, where, float(drive.get(key, 0.0)))
            dims.append(Dim(f"drive.{key}", "drive", key, None, lo, hi))
            for e, v in zip(ends, (lo, hi)):
                e[key] = int(round(v)) if key in DRIVE_COUNTS else v
        else:
            drive[key] = dist
    try:
        base["drive"] = scen_mod.normalise_drive(drive, src, "drive")
        for e in ends:
            scen_mod.normalise_drive({**base["drive"], **e}, src, "drive")
        if "sample_period_s" in base["drive"] or any("sample_period_s" in e for e in ends):
            scen_mod.refuse_sampled(coupling, src)
    except scen_mod.ScenarioError as exc:
        raise CampaignError(str(exc)) from None
    return dims


def _range(dist: Any, where: str, base_v: float) -> tuple[float, float]:
    if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in ("uniform", "relative"):
        raise CampaignError(f"{where}: expected {{ uniform = [lo, hi] }} or {{ relative = r }}, got {dist!r}")
    if "uniform" in dist:
        u = dist["uniform"]
        if not isinstance(u, list) or len(u) != 2:
            raise CampaignError(f"{where}.uniform: expected [lo, hi], got {u!r}")
        lo, hi = _num(u[0], where), _num(u[1], where)
    else:
        r = _num(dist["relative"], where)
        if not 0 <= r < 1:
            raise CampaignError(f"{where}.relative: a fraction in [0, 1), got {r:g}")
        lo, hi = sorted((base_v * (1 - r), base_v * (1 + r)))
    if lo > hi:
        raise CampaignError(f"{where}: lower {lo:g} > upper {hi:g}")
    return lo, hi


def _table(v: Any, defaults: dict[str, Any], where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise CampaignError(f"{where}: expected a table")
    for k in v:
        if k not in defaults:
            raise CampaignError(f"{where}.{k}: unknown key (allowed: {', '.join(sorted(defaults))})")
    out = {**defaults, **v}
    for k, d in defaults.items():
        if isinstance(d, bool) and not isinstance(out[k], bool):
            raise CampaignError(f"{where}.{k}: expected true or false, got {out[k]!r}")
    return out
