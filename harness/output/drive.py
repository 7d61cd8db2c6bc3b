"""What a results folder shows of a drive (a scenario's "drive" table, docs/drive.md): the
report's section on it and the figure ``drive_<case>.svg`` of each case run on one.

The recorded rows hold the true q and the commanded u_P; the voltage the armature saw and the
angle the encoder gave are the plant's own functions of them (its u_applied = clamp(u_P, -u_max,
u_max) and q_m = dq floor(q/dq + 1/2), dq = 2 pi / 2^encoder_bits: tests/test_drive.py), so they
are drawn from the rows and the drive's parameters without recording them twice.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from harness.output.results import Case, Results, atomic_write_text
from harness.output.svg import Figure

DEG = 180.0 / math.pi
# above this share of saturated samples the limit, not the law, sets the voltage
MOSTLY_SATURATED = 0.5


def on_drive(results: Results) -> list[Case]:
    return [c for c in results.cases if c.extra.get("drive")]


def applied(u: np.ndarray, u_max: float) -> np.ndarray:
    """The plant's u_applied: the amplifier's clamp (u_max 0: none)."""
    return np.clip(u, -u_max, u_max) if u_max > 0 else u


def encoder(q: np.ndarray, bits: int) -> np.ndarray:
    """The plant's q_m: q rounded to the nearest count (0 bits: ideal)."""
    if not bits:
        return q
    dq = 2.0 * math.pi / 2.0 ** bits
    return dq * np.floor(q / dq + 0.5)


def verdict(c: Case) -> str:
    """One sentence: can these gains run on this drive?"""
    h, h_lim = c.h, c.h_lim
    sat = c.extra.get("saturated_fraction")
    if h_lim and h > h_lim:
        words = (f"**these gains are not implementable on this drive**: its sample period {h:.4g} s is "
                 f"{h / h_lim:.3g} x the sampled loop's stability limit h_lim = {h_lim:.4g} s")
        if sat is not None:
            words += (f", and the voltage is at the limit in {100 * sat:.3g} % of the samples after "
                      f"0.1 s (the loop chatters at the limit instead of diverging)" if sat > MOSTLY_SATURATED
                      else f" ({100 * sat:.3g} % of the samples after 0.1 s saturated)")
        return words + "; `python -m harness design --for drive` gives gains for this period"
    if sat is not None and sat > MOSTLY_SATURATED:
        return (f"the voltage is at the limit in {100 * sat:.3g} % of the samples after 0.1 s: the "
                f"amplifier, not the law, sets the motion")
    return ("the sampled loop is stable at this period" + (f" and saturates in {100 * sat:.3g} % of the samples "
                                                          f"after 0.1 s" if sat is not None else ""))


def drive_rows(results: Results) -> list[dict[str, Any]]:
    rows = []
    for c in on_drive(results):
        d = c.extra["drive"]
        rows.append({"case": c.name, "sample period [us]": d.get("sample_period_s", c.h) * 1e6,
                     "h/h_lim": c.h / c.h_lim if c.h_lim else math.nan,
                     "u_max [V]": d.get("u_max_V", 0.0) or None, "encoder bits": d.get("encoder_bits") or None,
                     "current noise [A]": d.get("current_noise_A") or None, "seed": d.get("noise_seed"),
                     "delay [samples]": d.get("delay_samples", 0),
                     "saturated fraction": c.extra.get("saturated_fraction"),
                     "u_P rms [V]": c.extra.get("u_P_rms_V"),
                     "max ||q_tilde|| late [deg]": c.extra.get("max_q_tilde_late_deg"),
                     "||q_tilde(T)|| [deg]": c.extrema["q_tilde_norm_T"] * DEG})
    return rows


def departures(c: Case) -> list[str]:
    """How the case's drive departs from the ideal loop the paper's results assume, one clause per
    kind ([] without a drive): the report's figures and the checks' rows say it in these words."""
    d = c.extra.get("drive") or {}
    if not d:
        return []
    out = []
    if c.h_lim and c.h > c.h_lim:
        out.append(f"a sample period of {c.h / c.h_lim:.3g} h_lim")
    elif "sample_period_s" in d:
        out.append(f"a sample period of {c.h:.3g} s")
    if d.get("u_max_V"):
        sat = c.extra.get("saturated_fraction")
        out.append(f"a {d['u_max_V']:g} V limit" + (f" ({100 * sat:.3g} % of the samples saturated)"
                                                     if sat is not None else ""))
    if d.get("encoder_bits"):
        out.append(f"a {d['encoder_bits']}-bit encoder")
    if d.get("current_noise_A"):
        out.append(f"{d['current_noise_A']:g} A current noise")
    if d.get("delay_samples"):
        out.append("a one-sample delay")
    return out


def section(results: Results, md_table) -> list[str]:  # noqa: ANN001 (report.md_table)
    """The report's "On the drive" section (none without a drive)."""
    cases = on_drive(results)
    if not cases:
        return []
    L = ["## On the drive", "",
         "The controller read the sensors' q_m and I_m; the explicit coupling stepped at the drive's sample period. "
         "Saturated fraction: the share of the samples after 0.1 s in which a channel's commanded u_P is at or "
         "beyond u_max; u_P rms over both channels after 0.1 s; max ||q_tilde|| over the last half of [0, T].", "",
         md_table(drive_rows(results)), ""]
    for c in cases:
        L.append(f"- {c.name}: {verdict(c)}.")
        for w in dict.fromkeys(c.extra.get("warnings") or []):
            L.append(f"  - FMU warning: `{w}`")
    L.append("")
    return L


def figures(results: Results, out: Path) -> list[tuple[str, str, str]]:
    """drive_<case>.svg: commanded against applied voltage, measured against true tracking error;
    (file, title, caption) of each."""
    plots = []
    for c in on_drive(results):
        d, dr = c.data, c.extra["drive"]
        u_max, bits = float(dr.get("u_max_V", 0.0)), int(dr.get("encoder_bits", 0))
        fig = Figure(9, 6)
        axs = fig.subplots(2, 2, top=0.75, wspace=0.3, sharex=True)
        t = d["t"]
        for i in range(2):
            u = d[f"u_P[{i + 1}]"]
            a = axs[0, i]
            if np.max(np.abs(u)) > 10 * max(u_max, 1.0):   # far beyond the limit: decades above it
                a.set_yscale("symlog", linthresh=max(u_max, 1.0))
            a.plot(t, u, label="commanded u_P", lw=0.8)
            a.plot(t, applied(u, u_max), label="applied (amplifier)", lw=0.8, dashed=True)
            a.ylabel = f"u_P{i + 1} [V]"
            q, qd = d[f"q[{i + 1}]"], d[f"q_d[{i + 1}]"]
            b = axs[1, i]
            b.plot(t, (q - qd) * DEG, label="true q - q_d", lw=0.8)
            b.plot(t, (encoder(q, bits) - qd) * DEG, label="measured q_m - q_d", lw=0.8, dashed=True)
            b.ylabel = f"q_tilde{i + 1} [deg]"
            b.xlabel = "t [s]"
        axs[0, 0].legend(fontsize=8)
        axs[1, 0].legend(fontsize=8)
        how = departures(c) or ["ideal"]
        fig.suptitle(f"On the drive, case {c.name}\n" + "; ".join(how[:2]) + ("\n" + "; ".join(how[2:]) if how[2:] else ""),
                     fontsize=9)
        f = f"drive_{c.name}.svg"
        atomic_write_text(out / f, fig.svg(), durable=False)   # drawn again by `harness report` (plots._save)
        plots.append((f, f"On the drive, case {c.name}",
                      "commanded u_P against the voltage the amplifier applies (top; symmetric-log when the command goes "
                      "decades beyond the limit), the true "
                      "tracking error against the one the encoder measures (bottom), at the recorded rows"))
    return plots
