"""The Markdown report of a results folder: ``<out>/report.md``.

Contents: the verdict and the check table (pass/fail, each check's detail and its own table:
eps_q, V(0), delta_beta, ...), the cases table (beta, h, h_lim, steps, wall time, the extrema
over every step), the run's wall time and FMUs, the plots, and how the numbers were made.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from harness.output import drive, verdict
from harness.output.plots import Plot
from harness.output.results import Results, atomic_write_text

DEG = 180.0 / math.pi


def fmt(v: Any) -> str:
    """A table cell: floats to 4 significant digits, booleans as yes/no, lists elementwise."""
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    if isinstance(v, float):
        if v != v:
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    if v is None:
        return ""
    return str(v).replace("|", "\\|").replace("\n", " ")


def md_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    cols: list[str] = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    out = ["| " + " | ".join(fmt(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(out)


def check_rows(checks: list, require_guarantee: bool = False) -> list[dict[str, Any]]:
    rows = []
    for ch in checks:
        w = verdict.word(ch, require_guarantee)
        rows.append({"check": ch.name, "result": f"**{w}**" if ch.passed is False else w, "detail": ch.detail})
    return rows


def _kind(c: Any) -> str:
    return verdict.kind(c)


def headline(checks: list, require_guarantee: bool = False) -> str:
    """FAIL when a check that decides the exit status fails; PASS (observed, not guaranteed) when
    only Theorem 2's hypotheses fail and they do not decide it."""
    if verdict.failed(checks, require_guarantee):
        return "FAIL"
    return "PASS (observed, not guaranteed)" if any(not c.passed for c in checks) else "PASS"


def guarantee_note(checks: list) -> list[str]:
    hyp = [c for c in checks if _kind(c) == "hypothesis"]
    if not hyp:
        return []
    if all(c.passed for c in hyp):
        return ["Theorem 2's hypotheses (35)-(38) hold for these gains: with (39), the bound (40), Remark 2 "
                "and Corollary 1 are guaranteed, and were observed on these runs.", ""]
    return ["Theorem 2's hypotheses (35)-(38) **fail** for these gains (table below): the bound (40), "
            "Remark 2 and Corollary 1 were **observed** on these runs, **not guaranteed**. "
            "`python -m harness design` gives gains for which they hold; `checks.json` has every "
            "inequality under every reading.", ""]


def tolerance_lines(results: Results) -> list[str]:
    """The tolerance an error-controlled run ran with (one line per distinct tolerance)."""
    seen = []
    for c in results.cases:
        tol = c.extra.get("tolerance")
        if tol and tol not in seen:
            seen.append(tol)
    return [f"- Error control (Newton macro steps, ramp coupling, embedded estimate): rtol = {t['rtol']:g}, atol = {t['atol']:g} "
            f"(absolute tolerance per signal: " + ", ".join(f"{k} {v:.3g}" for k, v in t["atol_signals"].items())
            + "); each macro step's local error on q, q_dot, I_P, u_P kept below rtol x scale + atol "
              "(harness/coupling/newton.py)." for t in seen]


NEWTON_WORK = ("rollbacks", "newton_iterations", "halvings", "rejections")


def cases_rows(results: Results) -> list[dict[str, Any]]:
    """One row per case. A run whose master did Newton work (rollbacks, iterations: variable
    macro steps) gets its counts and its longest step; the explicit schemes' all-zero counts
    are left out."""
    newton = newton_run(results)
    h, steps = ("longest h", "macro steps") if newton else ("h", "steps")
    rows = []
    for c in results.cases:
        ex = c.extrema
        rows.append({
            "case": c.name, "beta": c.beta, "q_tilde(0) [deg]": c.q_tilde0_deg,
            f"{h} [us]": c.h * 1e6, "h_lim [us]": c.h_lim * 1e6, f"{h}/h_lim": c.h / c.h_lim if c.h_lim else math.nan,
            steps: c.n_steps, "wall [s]": c.wall_s,
            f"us/{steps[:-1]}": c.wall_s / c.n_steps * 1e6 if c.n_steps else math.nan,
            "max ||q_tilde|| [deg]": ex["max_q_tilde_norm"] * DEG, "at t [s]": ex["t_max_q_tilde_norm"],
            "||q_tilde(T)|| [deg]": ex["q_tilde_norm_T"] * DEG,
            "peak |u_P| [V]": ex["peak_abs_u_P"], "peak |I_P| [A]": ex["peak_abs_I_P"],
        })
        counts = c.extra.get("counts")
        if counts and newton:  # the Newton master's work
            rows[-1].update({"plant steps": counts["plant_steps"], "rollbacks": counts["rollbacks"],
                             "Newton iterations": counts["newton_iterations"], "halvings": counts["halvings"],
                             "rejections": counts.get("rejections", 0)})
        tol = c.extra.get("tolerance")
        if tol:  # an error-controlled run
            rows[-1].update({"rtol": tol["rtol"], "atol": tol["atol"]})
    return rows


def gains_rows(results: Results) -> list[dict[str, Any]]:
    seen, rows = set(), []
    for c in sorted(results.cases, key=lambda c: c.beta):
        if c.beta in seen:
            continue
        seen.add(c.beta)
        cp = c.controller_parameters
        rows.append({"beta": c.beta, "gamma_s": cp.get("gamma_s"), "gamma_e": cp.get("gamma_e"),
                     "gamma_I": cp.get("gamma_I"), "rho_Pm_hat": cp.get("rho_Pm_hat"),
                     "Gamma_I[1]": cp.get("Gamma_I[1]"), "h_lim [us]": c.h_lim * 1e6})
    return rows


H_LIM = "h_lim = min_i (L_i/R_i) ln((gamma_I + R_i)/(gamma_I - R_i)) (plant L, R; controller gamma_I)"


def master_lines(results: Results) -> list[str]:
    """How the master of this run steps: the explicit schemes' sampled-data loop, or the Newton
    master's macro steps (whose h is not h_fraction h_lim)."""
    if not newton_run(results):
        jacobi = str(results.summary.get("coupling", "")).startswith("jacobi")
        order = ("Jacobi coupling (libcosim's): both FMUs step from the values of the previous communication "
                 "point, the plant gets the controller's u_P one step late" if jacobi else
                 "Gauss-Seidel coupling ordered by the declared dependencies. At each t_k = k h: read the plant's "
                 "q, I_P; set them and the reference q_d(t_k), q_d_dot(t_k) on the controller; read its u_P(t_k) "
                 "(direct feedthrough); set it on the plant; step both to t_k + h")
        return ["- The master `harness/coupling/explicit.py` (fmpy's FMU2Slave / FMU3Slave level: FMI 2.0 "
                f"or 3.0 FMUs, the version of each above): {order}. A sampled-data loop with zero-order hold.",
                f"- Communication step: h = h_fraction x h_lim rounded down to T/n (or the requested h), with {H_LIM}."]
    caps = sorted({float(c.extra["h_max"]) for c in results.cases if "h_max" in c.extra})
    cap = f" (cap: {', '.join(f'{v:g}' for v in caps)} s, a safety limit)" if caps else ""
    if all(c.extra.get("tolerance") is None for c in results.cases):   # --h: fixed macro steps
        steps = ("- Macro steps: a fixed H (the requested h), halved where the iteration does not converge and "
                 "doubled back; no error control.")
    else:
        steps = (f"- Macro steps: from h_lim up, each H chosen by the error control (step doubling){cap}; a step "
                 "whose iteration does not converge is rolled back and halved.")
    return ["- The master `harness/coupling/newton.py`: per macro step [t, t + H], both FMUs' states saved at t; "
            "the plant steps with u_P held, the controller with q(t) over the step as the cubic Hermite curve "
            "through q, q_dot at both ends (input derivatives); u_P at t + H is solved for by a quasi-Newton "
            "iteration through rollback (fmi2SetFMUstate), so the coupling is implicit: it approximates the "
            "continuous-time closed loop, not a sampled-data one.",
            f"{steps} The cases table gives the longest H and the macro steps taken; h_lim (the explicit "
            f"schemes' limit, the unit of H) is {H_LIM}."]


def newton_run(results: Results) -> bool:
    """Whether the run's master did Newton work (rollbacks, Newton iterations: variable macro steps)."""
    return any(any((c.extra.get("counts") or {}).get(k) for k in NEWTON_WORK) for c in results.cases)


def render(results: Results, checks: list | None, checks_note: str | None, plots: list[Plot],
           require_guarantee: bool = False) -> str:
    s = results.summary
    sc = results.scenario
    L: list[str] = [f"# Co-simulation report: scenario `{sc.get('name', '?')}`", ""]
    if sc.get("description"):
        L += [sc["description"], ""]
    wall = s.get("wall_s")
    L += [f"- Results folder: `{results.path}`",
          f"- Cases: {len(results.cases)}; horizon T = {fmt(float(sc.get('T', math.nan)))} s; "
          f"betas {fmt(sc.get('betas'))}",
          f"- Wall time of the co-simulation: **{wall:.1f} s** with {s.get('jobs', '?')} worker(s) "
          f"on {s.get('cores', '?')} core(s)" if isinstance(wall, (int, float)) else "- Wall time: unknown"]
    for k in ("plant", "controller"):
        f = (s.get("fmus") or {}).get(k)
        if f:
            L.append(f"- {k} FMU: `{f.get('path')}` (FMI {f.get('fmiVersion', '2.0')}, {f.get('modelIdentifier')}, "
                     f"GUID {f.get('guid')}, "
                     f"sha256 {str(f.get('sha256', ''))[:12]})")
    L.append("")
    L += ["## Checks", ""]
    if checks is None:
        L += [f"**Checks not run**: {checks_note or 'unavailable'}.", ""]
    else:
        n_fail = sum(1 for c in checks if not c.passed)
        L += [f"**{headline(checks, require_guarantee)}**: {len(checks) - n_fail} of {len(checks)} checks pass.", "",
              *guarantee_note(checks), md_table(check_rows(checks, require_guarantee)), ""]
        for ch in checks:
            if ch.table:
                L += [f"### {ch.name}", "", fmt(ch.detail), "", md_table(list(ch.table)), ""]
    L += ["## Cases", "", "Extrema are taken over every communication step, not only the recorded rows.", "",
          md_table(cases_rows(results)), "", "Gains (29) and the step limit per beta:", "",
          md_table(gains_rows(results)), ""]
    L += drive.section(results, md_table)
    if plots:
        L += ["## Plots", ""]
        for p in plots:
            L += [f"### {p.title}", "", f"![{p.title}]({p.file})", "", p.caption, ""]
    c0 = results.cases[0] if results.cases else None
    L += ["## How the numbers were made", "",
          f"- Coupling scheme of this run: {results.summary.get('coupling', 'gauss-seidel')}.",
          *tolerance_lines(results),
          *master_lines(results),
          "- Initialisation in the paper's order: the plant at rest holding q(0) (u_hold = R I_P(0)); the "
          "controller gets u_bar = u_hold and latches q(0), I_P(0), q_d(0).",
          ]
    if c0 is not None:
        tr = c0.trajectory
        if tr.get("type") == "exponential":
            L.append(f"- Desired trajectory (not given in the paper): {tr.get('formula')}, q_d(0) = "
                     f"{fmt(tr.get('q_d0_deg'))} deg, q_f = {fmt(tr.get('q_f_deg'))} deg, a = {fmt(tr.get('a'))} 1/s.")
        else:
            L.append(f"- Desired trajectory from `{tr.get('file')}` (cubic spline, {tr.get('spline_bc')}).")
    L.append("")
    return "\n".join(L)


def write_report(results: Results, checks: list | None, checks_note: str | None, plots: list[Plot],
                 path: str | Path | None = None, require_guarantee: bool = False) -> Path:
    p = Path(path) if path is not None else results.path / "report.md"
    # no fsync: the report is written from the results folder, again by `harness report`
    atomic_write_text(p, render(results, checks, checks_note, plots, require_guarantee), durable=False)
    return p
