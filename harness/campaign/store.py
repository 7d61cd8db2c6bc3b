"""A campaign's folder OUT: nothing lost, nothing twice.

    OUT/campaign.json     the spec, its sha256 (``digest``), the FMUs' sha256, the sample count:
                          written before the first run; a rerun with another spec or other FMUs is
                          refused (one line), the same one resumes
    OUT/runs/s<sample>_b<k>.json   one small file per finished run (key: sample index, beta's
                          index k in the spec's betas), written atomically (temporary file +
                          os.replace) before the run is counted: a killed campaign leaves whole
                          files only, and a run written twice is the same file
    OUT/samples.csv       rebuilt from runs/ in (sample, beta) order once every run is there
                          (left untouched when it already says that)
    OUT/worst_case.json, OUT/summary.json, OUT/report.md, OUT/*.svg   the analysis

Floats in runs/ and samples.csv are written with repr (they read back to the same double), so
samples.csv is byte-identical whatever the engine, the order the runs finished or the resumes.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from harness.campaign.spec import CampaignError
from harness.output.results import atomic_write_text

META = "campaign.json"
RUNS = "runs"
SAMPLES = "samples.csv"
RUN_RE = re.compile(r"^s(\d+)_b(\d+)\.json$")
FIXED_HEAD = ("sample", "beta")
METRIC_COLUMNS = ("max_q_tilde_deg", "q_tilde_T_deg", "peak_u_P_V", "peak_I_P_A", "t_max_q_tilde_s")
TAIL = ("status", "reason")


def run_file(out: Path, sample: int, k: int) -> Path:
    return out / RUNS / f"s{sample:07d}_b{k}.json"


OVERWRITTEN = ("summary.json", "report.md")   # files a campaign writes that a run's results folder has too


def prepare(out: Path, meta: dict[str, Any]) -> None:
    """Create OUT, or check that it belongs to the same campaign (CampaignError otherwise)."""
    theirs = [f for f in OVERWRITTEN if (out / f).is_file()]
    if theirs and not (out / META).is_file():   # e.g. -o results/paper: a run's results
        raise CampaignError(f"{out}: holds {' and '.join(theirs)} of something else than a campaign (a run's "
                            "results?), which a campaign would overwrite; choose another -o")
    try:
        if out.exists() and not out.is_dir():
            raise CampaignError(f"{out}: the output folder is a file")
        (out / RUNS).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CampaignError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
    p = out / META
    if p.is_file():
        try:
            old = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CampaignError(f"{p}: unreadable ({exc}); remove OUT or choose another") from None
        if old.get("digest") != meta["digest"]:
            raise CampaignError(f"{out}: holds another campaign (spec sha256 {str(old.get('digest'))[:12]}, this "
                                f"one {meta['digest'][:12]}): refusing to mix; choose another -o")
        if old.get("fmus") != meta["fmus"]:
            raise CampaignError(f"{out}: was run with other FMUs (sha256 differ): refusing to mix; choose another -o")
        return
    for stale in (out / RUNS).glob("*.json"):  # runs without campaign.json are of no known campaign
        raise CampaignError(f"{out}: has runs/ but no {META}: not a campaign folder this command made")
    atomic_write_text(p, json.dumps(meta, indent=1, sort_keys=True) + "\n")


def finished(out: Path) -> set[tuple[int, int]]:
    """(sample, beta index) of every run on disk."""
    got = set()
    for p in (out / RUNS).iterdir() if (out / RUNS).is_dir() else []:
        m = RUN_RE.match(p.name)
        if m:
            got.add((int(m.group(1)), int(m.group(2))))
    return got


def write_run(out: Path, k: int, record: dict[str, Any]) -> None:
    atomic_write_text(run_file(out, int(record["sample"]), k), json.dumps(clean(record), sort_keys=True) + "\n")


def read_run(out: Path, sample: int, k: int) -> dict[str, Any]:
    p = run_file(out, sample, k)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CampaignError(f"{p}: unreadable ({exc})") from None


def clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if hasattr(v, "item") and not isinstance(v, (str, bytes)):
        return clean(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    return v


def columns(sampled: list[str], records: list[dict[str, Any]]) -> list[str]:
    extra = sorted({k for r in records for k in r} - set(FIXED_HEAD) - set(sampled) - set(METRIC_COLUMNS)
                   - set(TAIL) - {"values"})
    return [*FIXED_HEAD, *sampled, *METRIC_COLUMNS, *extra, *TAIL]


def cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    s = str(v)
    if any(ch in s for ch in ",\"\n"):
        return '"' + s.replace('"', '""') + '"'
    return s


def write_samples(out: Path, sampled: list[str], values: list[list[float]], betas: list[float]) -> list[dict[str, Any]]:
    """samples.csv from runs/, in (sample, beta) order; the records (with their sampled values)."""
    records = []
    for i, vals in enumerate(values):
        for k in range(len(betas)):
            r = read_run(out, i, k)
            r.update(zip(sampled, vals))
            records.append(r)
    cols = columns(sampled, records)
    lines = [",".join(cols)] + [",".join(cell(r.get(c)) for c in cols) for r in records]
    text = "\n".join(lines) + "\n"
    try:
        same = (out / SAMPLES).read_text(encoding="utf-8") == text
    except (OSError, UnicodeDecodeError):
        same = False
    if not same:  # a rerun of a finished campaign leaves the file as it is
        atomic_write_text(out / SAMPLES, text)
    return records
