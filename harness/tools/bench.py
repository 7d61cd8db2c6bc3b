"""``python -m harness bench``: the cost per communication step of several masters on the RLED
pair, and the FMUs' own compute.

Setup: the paper's case "caption" at beta = 2, h = 0.5 h_lim rounded DOWN to whole nanoseconds
(libcosim's clock is an integer number of ns; every master gets the same h), N steps (default
2e5) from t = 0, each master timed over R repetitions (default 5) with fresh, initialised FMUs;
the initialisation is not timed. Masters:

  c_loop      the limit: the C kernel calling fmi2GetReal/SetReal/DoStep of the fmpy-loaded FMUs
              directly, in the master's order, no recording (harness/coupling/kernels/fastloop.c fl_bare_ref);
              the controller gets the same reference q_d(t_k), q_d_dot(t_k) as from our master,
              evaluated before the timing (so the FMUs do the same work: with the reference left
              at 0, fl_bare, the FMUs' own work is cheaper, by about 20 ns per step)
  fast        our master's fast path: the Gauss-Seidel scheme with loop="c" (the kernel per block of 8192
              steps, the reference per block with numpy, extrema, decimated recording, checks)
  python      our master's pure Python reference loop (loop="python"), same recording
  fmpy_naive  a naive fmpy loop: get_real/set_real/do_step of harness.system.fmu.Fmu (fmpy's
              FMU2Slave getReal/setReal/doStep) with Python lists every step
  libcosim    libcosimpy (libcosim's fixed-step algorithm): both FMUs, the 6 connections, the
              reference held at q_d(0) (not connected). libcosim's fixed-step master steps all
              slaves in parallel from the values of the previous communication point: a Jacobi
              coupling (the controller's u_P reaches the plant one step later), not our
              Gauss-Seidel; at h = 0.5 h_lim that is at the Jacobi limit, so this run is only a
              cost figure and its trajectory is not compared
  container   a container FMU made by ``fmucontainer -sequential`` (fmu-manipulation-toolbox) of
              the two FMUs with the 6 links, its internal step = h, run through fmpy: per step
              one fmi2SetReal of the reference and one fmi2DoStep, through fmpy's ctypes
              function pointers as our master calls them

End to end: ``python -m harness paper`` as a subprocess (all 9 cases, T = 5 s,
checks, figures, report), with the explicit Gauss-Seidel master (target: at most 30 s wall) and
with the Newton master (target: at most 3 s wall), P runs each (default 3; --paper-runs 0 skips
them); also each run's plant fmi2DoStep count (from summary.json), the checks' verdict and the
largest monolithic deviation (from checks.json).

FMU compute: N calls of each FMU's fmi2DoStep alone at h = 1e-6 s, timed in C (fl_time_dostep),
inputs held; and the floor of the plant's DoStep: its one RK4 sub-step (h <= h_max) is one call of
the generated rled_rk4 (4 right-hand-side evaluations), timed alone in C from the plant FMU's own
sources/rled_gen.c compiled as the FMU compiles it (-std=c11 -O2); the controller's floor: the
arithmetic of one held-input step (the observer (15) at the new inputs and its exact advance),
timed alone in C from its sources/oya_eqs.c.

--fmi 3 runs all of it on the FMI 3.0 FMUs (dist/*_fmi3.fmu: fmi3GetFloat64 / fmi3SetFloat64 /
fmi3DoStep; the kernels' FMI 3.0 branch); libcosim and fmucontainer may not take them (a master
that fails is reported as failed, the others still run).

--baseline REV|DIR: the Newton paper and the full campaign also against another revision, the
two alternating in the same run (harness/tools/bench_baseline.py).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from harness import coupling
from harness.coupling.kernels import build as kernel_build, fastloop
from harness.execution import case as case_run
from harness.system.plan import CasePlan
from harness.coupling import explicit
from harness.system import layout
from harness.observe import observers
from harness.system import pair
from harness.system import paths
from harness.execution import planning
from harness.execution import scenario
from harness.tools import bench_baseline, bench_markdown
from harness.tools.end_to_end import run_paper

ROOT = paths.ROOT
DEFAULT_OUT = ROOT / "results" / "bench.json"
MASTERS = ("c_loop", "fast", "python", "fmpy_naive", "libcosim", "container")


def bench_plan(beta: float, n: int, loop: str, out_dir: Path, fmi: int = 2) -> CasePlan:
    """The paper's caption case at beta, h = 0.5 h_lim rounded down to whole ns, n steps, with the
    FMUs of FMI version fmi (paths.DEFAULT_FMUS)."""
    d = {"T": 5.0, "betas": [beta], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}]}
    (plan,) = planning.make_plans(scenario.from_dict(d), out_dir, *paths.DEFAULT_FMUS[fmi], loop=loop)
    h_ns = math.floor(0.5 * plan.h_lim * 1e9)
    plan.h = h_ns * 1e-9
    plan.n_steps = n
    plan.T = n * plan.h
    plan.stride = observers.recording_stride(plan.T, plan.h, plan.max_rows, plan.max_dt)
    return plan


def _timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------------ masters

def run_c_loop(plan: CasePlan) -> float:
    cp = pair.initialise(plan, "_bench")
    try:
        k = fastloop.Kernel(cp.plant, cp.controller,
                            (cp.plant.vrs(layout.PLANT_OUT), cp.controller.vrs(layout.CTRL_IN),
                             cp.controller.vrs(layout.CTRL_OUT), cp.plant.vrs(layout.PLANT_IN)),
                            layout.W, (layout.OFF_PLANT_OUT, layout.OFF_CTRL_IN, layout.OFF_CTRL_OUT, 0),
                            plan.h, False)
        # the reference at t_0 .. t_{n-1}, as the master evaluates it (not timed)
        qd, qdd = explicit.reference_rows(plan.make_trajectory(), np.arange(plan.n_steps, dtype=np.int64) * plan.h)
        ref = (qd.ctypes.data, qdd.ctypes.data, plan.n_steps, layout.BUF["q_d[1]"])
        res: list = []
        w = _timed(lambda: res.append(k.bare(0, plan.n_steps, ref)))
        if res[0] is not None:
            raise RuntimeError(f"c_loop: call {res[0].call} failed at step {res[0].j}")
        return w
    finally:
        cp.free()


def run_master_loop(plan: CasePlan) -> float:
    cp = pair.initialise(plan, "_bench")
    try:
        obs, _ = case_run.observers(plan, cp)
        return _timed(lambda: coupling.scheme(plan.coupling).run(cp, plan, obs))
    finally:
        cp.free()


def run_fmpy_naive(plan: CasePlan) -> float:
    cp = pair.initialise(plan, "_bench")
    try:
        P, C = cp.plant, cp.controller
        v_pout, v_cin = cp.plant.vrs(layout.PLANT_OUT), cp.controller.vrs(layout.CTRL_IN)
        v_cout, v_pin = cp.controller.vrs(layout.CTRL_OUT), cp.plant.vrs(layout.PLANT_IN)
        h, n = plan.h, plan.n_steps
        ts = np.arange(n) * h
        qd, qdd = plan.make_trajectory().evaluate(ts)
        ref = np.hstack([qd, qdd]).tolist()
        tl = ts.tolist()

        def loop() -> None:
            for k in range(n):
                y = P.get_real(v_pout)
                C.set_real(v_cin, y[2:6] + ref[k])
                u = C.get_real(v_cout)
                P.set_real(v_pin, u[:2])
                C.do_step(tl[k], h)
                P.do_step(tl[k], h)
        return _timed(loop)
    finally:
        cp.free()


def run_libcosim(plan: CasePlan) -> float:
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    log_output_level(CosimLogLevel.ERROR)
    cp = pair.initialise(plan, "_probe")   # u_hold and the variable references
    try:
        u_hold, vr_p, vr_c = cp.u_hold, dict(cp.plant.vr), dict(cp.controller.vr)
    finally:
        cp.free()
    h_ns = round(plan.h * 1e9)
    ex = CosimExecution.from_step_size(step_size=h_ns)
    ip = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(plan.plant_path).resolve()), instance_name="plant"))
    ic = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(plan.controller_path).resolve()),
                                            instance_name="controller"))
    for name, v in (("q0[1]", plan.q0[0]), ("q0[2]", plan.q0[1])):
        ex.real_initial_value(ip, vr_p[name], v)
    qd0, qdd0 = plan.make_trajectory()(0.0)
    for name, v in (("beta", plan.beta), ("u_bar[1]", u_hold[0]), ("u_bar[2]", u_hold[1]),
                    ("q_d[1]", qd0[0]), ("q_d[2]", qd0[1]), ("q_d_dot[1]", qdd0[0]), ("q_d_dot[2]", qdd0[1])):
        ex.real_initial_value(ic, vr_c[name], float(v))
    for fr, fv, to, tv in pair.CONNECTIONS:
        src, dst = (ip, ic) if fr == "plant" else (ic, ip)
        sv, dv = (vr_p, vr_c) if fr == "plant" else (vr_c, vr_p)
        ex.connect_real_variables(src, sv[fv], dst, dv[tv])
    ok = ex.step(1)          # initialisation and the first step, not timed
    if not ok:
        raise RuntimeError("libcosim: the first step failed")
    res: list = []
    w = _timed(lambda: res.append(ex.step(plan.n_steps)))
    if not res[0]:
        raise RuntimeError("libcosim: stepping failed")
    ex.stop()
    return w


CONTAINER_CSV = """rule;from_fmu;from_port;to_fmu;to_port
FMU;rled_plant.fmu;;;
FMU;oya_controller.fmu;;;
""" + "".join(f"LINK;{'rled_plant' if a == 'plant' else 'oya_controller'}.fmu;{b};"
              f"{'rled_plant' if c == 'plant' else 'oya_controller'}.fmu;{d}\n"
              for a, b, c, d in pair.CONNECTIONS) + "".join(
    f"INPUT;;{n};oya_controller.fmu;{n}\n" for n in layout.CTRL_IN[4:]) + "".join(
    f"OUTPUT;rled_plant.fmu;{n};;\n" for n in ("q[1]", "q[2]", "I_P[1]", "I_P[2]"))


def make_container(plan: CasePlan, work: Path) -> Path:
    """fmucontainer -sequential of the two FMUs, internal step h; the container's path."""
    work.mkdir(parents=True, exist_ok=True)
    shutil.copy(plan.plant_path, work / "rled_plant.fmu")
    shutil.copy(plan.controller_path, work / "oya_controller.fmu")
    (work / "pair.csv").write_text(CONTAINER_CSV)
    exe = Path(sys.executable).parent / "fmucontainer"
    cmd = [str(exe), "-container", f"pair.csv:{plan.h!r}", "-sequential", "-auto-parameter", "-fmu-directory", "."]
    r = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
    out = work / "pair.fmu"
    if r.returncode != 0 or not out.is_file():
        raise RuntimeError(f"fmucontainer failed: {(r.stderr or r.stdout).strip()[-500:]}")
    return out


def run_container(plan: CasePlan, fmu_path: Path, u_hold: list[float]) -> float:
    from harness.system.fmu import load
    f = load(fmu_path, "container")
    try:
        sets = {"rled_plant.q0[1]": plan.q0[0], "rled_plant.q0[2]": plan.q0[1],
                "oya_controller.beta": plan.beta, "oya_controller.u_bar[1]": u_hold[0],
                "oya_controller.u_bar[2]": u_hold[1]}
        sets = {k: v for k, v in sets.items() if k in f.vr}
        f.set(sets)
        f.setup_experiment(0.0)
        f.enter_initialization_mode()
        f.exit_initialization_mode()
        h, n = plan.h, plan.n_steps
        ts = np.arange(n) * h
        qd, qdd = plan.make_trajectory().evaluate(ts)
        ref = np.ascontiguousarray(np.hstack([qd, qdd]))
        vr = (ctypes.c_uint * 4)(*f.vrs(layout.CTRL_IN[4:]))
        _, cset, cstep = explicit.raw_functions(f)
        comp = f.component_address()
        a_vr, base = ctypes.addressof(vr), ref.ctypes.data
        tl = ts.tolist()

        def loop() -> None:
            for k in range(n):
                if cset(comp, a_vr, 4, base + 32 * k) > 1 or cstep(comp, tl[k], h, 1) > 1:
                    raise RuntimeError(f"container: failed at step {k}: {f.messages(2)[-1:]}")
        w = _timed(loop)
        return w
    finally:
        try:
            f.terminate()
        except Exception:  # noqa: BLE001
            pass
        f.free()


# ------------------------------------------------------------------------------- FMU compute

def dostep_ns(plan: CasePlan, h: float, n: int) -> dict[str, float]:
    cp = pair.initialise(plan, "_dostep")
    try:
        lib = fastloop.library()
        out = {}
        # the controller's u_P(0) on the plant, like the loop's first step
        cp.plant.set({"u_P[1]": cp.u0[0], "u_P[2]": cp.u0[1]})
        for key, f in (("controller", cp.controller), ("plant", cp.plant)):
            fm = fastloop.fmi_functions(f)
            t0 = time.perf_counter()
            st = lib.fl_time_dostep(ctypes.byref(fm), 0.0, h, n)
            w = time.perf_counter() - t0
            if st:
                raise RuntimeError(f"{key} {f.function_name('step')} failed ({st}) while timing")
            out[key] = w / n * 1e9
        return out
    finally:
        cp.free()


def controller_fmi3_over_fmi2(beta: float, work: Path, n: int, reps: int = 5) -> dict[str, Any]:
    """The controller's fmi3DoStep against its fmi2DoStep (held inputs, h = 1e-6 s, n calls timed
    in C per repetition), the two versions alternating in the same run: ns per call, median of
    each, and their ratio."""
    plans = {v: bench_plan(beta, 1, "c", work / f"fmi{v}", v) for v in (2, 3)}
    ns: dict[int, list[float]] = {2: [], 3: []}
    for _ in range(reps):
        for v, plan in plans.items():
            ns[v].append(dostep_ns(plan, 1e-6, n)["controller"])
    med = {v: statistics.median(x) for v, x in ns.items()}
    return {"ns_fmi2": med[2], "ns_fmi3": med[3], "ratio": med[3] / med[2], "runs_fmi2": ns[2], "runs_fmi3": ns[3]}


def rk4_floor_ns(plan: CasePlan, n: int, work: Path) -> dict[str, Any]:
    """ns per rled_rk4 call, compiled from the plant FMU's sources/ like the FMU."""
    src = work / "plant_sources"
    with zipfile.ZipFile(plan.plant_path) as z:
        z.extractall(src)
    s = src / "sources"
    so = work / "rk4floor.so"
    gen_o, drv_o = work / "rled_gen.o", work / "rk4_floor.o"
    for cmd in (["gcc", "-std=c11", "-O2", "-fPIC", f"-I{s}", "-c", str(s / "rled_gen.c"), "-o", str(gen_o)],
                ["gcc", "-std=c11", "-O2", "-fPIC", "-Wall", "-Wextra", "-Werror", f"-I{s}", "-c",
                 str(kernel_build.SRC_DIR / "rk4_floor.c"), "-o", str(drv_o)],
                ["gcc", "-shared", "-o", str(so), str(gen_o), str(drv_o), "-lm"]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()[-400:]}")
    lib = ctypes.CDLL(str(so))
    sizes = (ctypes.c_longlong * 5)()
    lib.fl_rk4_sizes(sizes)
    nx, nu, nt, npar = sizes[0], sizes[1], sizes[2], sizes[3]
    cp = pair.initialise(plan, "_rk4")
    try:
        pp = cp.plant_parameters
        x0 = [plan.q0[0], plan.q0[1], 0.0, 0.0, cp.y0["I_P[1]"], cp.y0["I_P[2]"]][:nx]
        u = cp.u0[:nu]
    finally:
        cp.free()
    D = ctypes.c_double
    x = (D * nx)(*x0)
    ua = (D * nu)(*u)
    tau = (D * nt)()
    # the parameter vector's layout is the generator's; physical values (1.0 where unknown) only
    # keep the arithmetic in the normal range: the cost does not depend on them
    par = (D * npar)(*([1.0] * npar))
    lib.fl_rk4_time.restype = D
    lib.fl_rk4_time.argtypes = [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                ctypes.c_void_p, D]
    if nx > 64:
        raise RuntimeError(f"rled_rk4 has {nx} states (the driver takes at most 64)")
    w = lib.fl_rk4_time(n, ctypes.addressof(x), ctypes.addressof(ua), ctypes.addressof(tau),
                        ctypes.addressof(par), 1e-6)
    del pp
    return {"ns_per_rk4_substep": w / n * 1e9, "rhs_evaluations_per_substep": 4,
            "ns_per_rhs_evaluation": w / n * 1e9 / 4, "n_params": int(npar)}


def ctrl_floor_ns(plan: CasePlan, n: int, work: Path, h: float = 1e-6) -> dict[str, Any]:
    """ns per held-input step of the controller's equations (harness/coupling/kernels/ctrl_floor.c),
    compiled from the controller FMU's sources/ like the FMU, at the case's gains."""
    src = work / "controller_sources"
    with zipfile.ZipFile(plan.controller_path) as z:
        z.extractall(src)
    s = src / "sources"
    so = work / "ctrlfloor.so"
    objs = [work / "oya_eqs.o", work / "ctrl_floor.o"]
    for cmd in (["gcc", "-std=c11", "-O2", "-fPIC", f"-I{s}", "-c", str(s / "oya_eqs.c"), "-o", str(objs[0])],
                ["gcc", "-std=c11", "-O2", "-fPIC", "-Wall", "-Wextra", "-Werror", f"-I{s}", "-c",
                 str(kernel_build.SRC_DIR / "ctrl_floor.c"), "-o", str(objs[1])],
                ["gcc", "-shared", "-o", str(so), *map(str, objs), "-lm"]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()[-400:]}")
    lib = ctypes.CDLL(str(so))
    cp = pair.initialise(plan, "_ctrl")
    try:
        c = cp.controller_parameters
        g = [c["gamma_s"], c["gamma_e"], c["gamma_I"]]
        d = [c["beta"], c["rho_Pm_hat"], c["R_hat[1]"], c["R_hat[2]"], c["K_PN_hat[1]"], c["K_PN_hat[2]"],
             c["K_e_hat[1]"], c["K_e_hat[2]"], cp.u_hold[0], cp.u_hold[1]]
    finally:
        cp.free()
    D = ctypes.c_double
    lib.fl_ctrl_time.restype = D
    lib.fl_ctrl_time.argtypes = [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, D,
                                 ctypes.c_void_p]
    ga, da, qt, wi = (D * 3)(*g), (D * 10)(*d), (D * 2)(0.087, -0.087), (D * 4)()
    w = lib.fl_ctrl_time(n, ctypes.addressof(ga), ctypes.addressof(da), ctypes.addressof(qt), h,
                         ctypes.addressof(wi))
    return {"ns_per_step": w / n * 1e9}


# ---------------------------------------------------------------------------------------- main

END_TO_END = {"paper_explicit": ("gauss-seidel", 30.0), "paper_newton": ("newton", 3.0)}  # coupling, target [s]


def run_end_to_end(runs: int, work: Path, only: list[str] | None, log: Callable[[str], None],
                   fmi: int = 2) -> dict[str, Any]:
    out: dict[str, Any] = {}
    names = [n for n in END_TO_END if not only or n in only]
    if runs <= 0 or not names:
        return out
    log("")
    log(f"  end to end: python -m harness paper (every case, checks, figures, report), {runs} run(s) each")
    for name in names:
        coupling, target = END_TO_END[name]
        try:
            got = [run_paper(coupling, work / f"{name}_{i}", fmi) for i in range(runs)]
        except Exception as exc:  # noqa: BLE001
            out[name] = {"error": str(exc)}
            log(f"  {name:<15} failed: {exc}")
            continue
        walls = [g["wall_s"] for g in got]
        r = {**_stats(walls), "target_s": target, "met": statistics.median(walls) <= target,
             "all_pass": all(g["all_pass"] for g in got), "plant_steps": got[0]["plant_steps"],
             "max_mono_relative": got[0]["max_mono_relative"]}
        out[name] = r
        log(f"  {name:<15} wall {r['median']:6.2f} s (min {r['min']:.2f}, max {r['max']:.2f}), target <= {target:g} s: "
            f"{'met' if r['met'] else 'NOT met'}; checks {'pass' if r['all_pass'] else 'FAIL'}; "
            f"{r['plant_steps']:,} plant doSteps; largest monolithic deviation "
            f"{100 * (r['max_mono_relative'] or math.nan):.3g} % of max ||q_tilde||")
    if "error" not in out.get("paper_explicit", {"error": 1}) and "error" not in out.get("paper_newton", {"error": 1}):
        ratio = out["paper_explicit"]["plant_steps"] / out["paper_newton"]["plant_steps"]
        out["plant_steps_explicit_over_newton"] = ratio
        log(f"  the Newton master makes {ratio:.0f}x fewer plant doSteps than the explicit one")
    return out


CONVERGENCE_RTOLS = (1e-2, 1e-3, 1e-4)
CONVERGENCE_BETAS = (2.0, 10.0)


def newton_errors(sim: case_run.Simulated, plan: CasePlan) -> dict[str, float]:
    """The Newton run's recorded rows against the monolithic solution at their times: q_tilde as
    a share of max ||q_tilde_mono||, and the worst u_P[i], I_P[i] over the decade windows of the
    electrical check, as a share of each window's largest |value|."""
    from types import SimpleNamespace

    from harness.paper import checks, monolithic
    r = sim.rows
    t = r[:, 0]
    mono = monolithic.simulate(sim.summary["plant_parameters"], sim.summary["controller_parameters"],
                               np.array(plan.q0), plan.make_trajectory(), t)
    qt = r[:, [layout.COL["q[1]"], layout.COL["q[2]"]]] - r[:, [layout.COL["q_d[1]"], layout.COL["q_d[2]"]]]
    e_q = float(np.max(np.linalg.norm(qt - mono["q_tilde"], axis=1)) /
                np.max(np.linalg.norm(mono["q_tilde"], axis=1)))
    case = SimpleNamespace(name=plan.name, beta=plan.beta, T=plan.T,
                           data={c: r[:, layout.COL[c]] for c in checks.ELECTRICAL})
    rows = checks.electrical_rows(case, t, mono)
    by = {}
    for name in checks.ELECTRICAL:
        by[name] = max(x["relative"] for x in rows if x["signal"] == name)
    return {"q_tilde": e_q, "electrical": max(by.values()), **by,
            "alternations": sum(x["alternations"] for x in rows if x["from_s"] == checks.ELEC_FROM)}


def run_convergence(work: Path, log: Callable[[str], None], rtols=CONVERGENCE_RTOLS,  # noqa: ANN001
                    betas=CONVERGENCE_BETAS, T: float | None = None, fmi: int = 2) -> dict[str, Any]:
    """Tolerance proportionality of the Newton master: the paper's zero case at each beta, run
    at each rtol (default atol), its errors against the monolithic solution and its plant
    doSteps (the C kernel)."""
    out: dict[str, Any] = {"rtols": list(rtols), "cases": []}
    log("")
    log("  Newton error control, tolerance proportionality: case zero (q_tilde(0) = 0), "
        "errors against the monolithic solution (q_tilde: share of max ||q_tilde||; u_P, I_P: the worst "
        "decade window, share of its largest |value|)")
    log(f"  {'beta':>5} {'rtol':>7} {'q_tilde':>9} {'u_P, I_P':>9} {'plant doSteps':>14} {'rejections':>11}")
    for beta in betas:
        for rtol in rtols:
            sc = scenario.load_scenario(None).with_overrides(betas=[beta], cases=["zero"], coupling="newton",
                                                             rtol=rtol, T=T)
            plan = planning.make_plans(sc, work / "conv", *paths.DEFAULT_FMUS[fmi])[0]
            sim = case_run.simulate(plan)
            err = newton_errors(sim, plan)
            c = sim.summary["counts"]
            row = {"beta": beta, "rtol": rtol, **err, "plant_steps": c["plant_steps"],
                   "macro_steps": c["macro_steps"], "rejections": c["rejections"]}
            out["cases"].append(row)
            log(f"  {beta:5g} {rtol:7.0e} {100 * err['q_tilde']:8.3g}% {100 * err['electrical']:8.3g}% "
                f"{c['plant_steps']:14,} {c['rejections']:11,}")
    for beta in betas:
        rs = [x for x in out["cases"] if x["beta"] == beta]
        lo, hi = rs[0], rs[-1]
        worst = lambda x: max(x["q_tilde"], x["electrical"])  # noqa: E731
        ratio = worst(lo) / worst(hi) if worst(hi) > 0 else math.inf
        out[f"worst_ratio_beta{beta:g}"] = ratio
        log(f"  beta = {beta:g}: worst error at rtol {lo['rtol']:g} / at rtol {hi['rtol']:g} = {ratio:.3g}")
    return out


def machine() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def _stats(xs: list[float]) -> dict[str, Any]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs),
            "spread": (max(xs) - min(xs)), "runs": xs}


def run_bench(steps: int = 200_000, reps: int = 5, beta: float = 2.0, only: list[str] | None = None,
              dostep_calls: int = 1_000_000, log: Callable[[str], None] = print,
              paper_runs: int = 3, fmi: int = 2) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="harness-bench-"))
    try:
        plan_c = bench_plan(beta, steps, "c", work, fmi)
        plan_py = bench_plan(beta, steps, "python", work, fmi)
        log(f"bench: RLED pair (FMI {fmi}.0 FMUs), caption case, beta = {beta:g}, h = {plan_c.h * 1e9:.0f} ns "
            f"(0.5 h_lim = {0.5 * plan_c.h_lim * 1e9:.1f} ns, rounded down to whole ns), {steps:,} steps, "
            f"{reps} repetitions")
        cp = pair.initialise(plan_c, "_uhold")
        u_hold = list(cp.u_hold)
        cp.free()
        runners: dict[str, Callable[[], float]] = {
            "c_loop": lambda: run_c_loop(plan_c), "fast": lambda: run_master_loop(plan_c),
            "python": lambda: run_master_loop(plan_py), "fmpy_naive": lambda: run_fmpy_naive(plan_py),
            "libcosim": lambda: run_libcosim(plan_c)}
        notes: dict[str, str] = {
            "c_loop": "plain C loop (fl_bare_ref): the FMU calls only, the reference q_d, q_d_dot given as "
                      "precomputed data (the same values as our master's), no recording",
            "libcosim": "libcosimpy fixed-step execution: Jacobi-like (every slave steps from the previous "
                        "communication point's values; u_P reaches the plant one step late); reference held "
                        "at q_d(0); cost only, trajectory not compared",
            "container": "fmucontainer -sequential, internal step = h; per step one fmi2SetReal (reference) + "
                         "one fmi2DoStep through fmpy's ctypes pointers"}
        try:
            cont = make_container(plan_c, work / "container")
            runners["container"] = lambda: run_container(plan_c, cont, u_hold)
        except Exception as exc:  # noqa: BLE001
            notes["container"] = f"not run: {exc}"
        results: dict[str, Any] = {}
        for name in MASTERS:
            if only and name not in only:
                continue
            if name not in runners:
                log(f"  {name:<11} skipped: {notes.get(name)}")
                continue
            try:
                us = [runners[name]() / steps * 1e6 for _ in range(reps)]
            except Exception as exc:  # noqa: BLE001
                notes[name] = f"failed: {type(exc).__name__}: {exc}"
                log(f"  {name:<11} failed: {exc}")
                continue
            results[name] = _stats(us)
            log(f"  {name:<11} {results[name]['median']:8.3f} us/step  "
                f"(min {results[name]['min']:.3f}, max {results[name]['max']:.3f})")
        ref_fast = results.get("fast", {}).get("median")
        ref_c = results.get("c_loop", {}).get("median")
        for r in results.values():
            r["ratio_to_fast"] = r["median"] / ref_fast if ref_fast else None
            r["ratio_to_c_loop"] = r["median"] / ref_c if ref_c else None
        log("")
        log(f"  {'master':<11} {'us/step':>9} {'spread':>8} {'x fast':>8} {'x C loop':>9}")
        for name, r in results.items():
            log(f"  {name:<11} {r['median']:9.3f} {r['spread']:8.3f} {r['ratio_to_fast'] or math.nan:8.2f} "
                f"{r['ratio_to_c_loop'] or math.nan:9.2f}")
        for name, note in notes.items():
            log(f"  note {name}: {note}")
        compute = dostep_ns(plan_c, 1e-6, dostep_calls)
        try:
            floor = rk4_floor_ns(plan_c, dostep_calls, work)
        except Exception as exc:  # noqa: BLE001
            floor = {"error": str(exc)}
        try:
            cfloor = ctrl_floor_ns(plan_c, dostep_calls, work)
        except Exception as exc:  # noqa: BLE001
            cfloor = {"error": str(exc)}
        compute_out = {"h": 1e-6, "calls": dostep_calls, "ns_per_plant_dostep": compute["plant"],
                       "ns_per_controller_dostep": compute["controller"], "plant_floor": floor,
                       "controller_floor": cfloor}
        if "ns_per_rk4_substep" in floor:
            compute_out["plant_dostep_over_floor"] = compute["plant"] / floor["ns_per_rk4_substep"]
        if "ns_per_step" in cfloor:
            compute_out["controller_dostep_over_floor"] = compute["controller"] / cfloor["ns_per_step"]
        log("")
        log(f"  FMU compute at h = 1e-6 s ({dostep_calls:,} calls each, timed in C): plant fmi{fmi}DoStep "
            f"{compute['plant']:.0f} ns, controller fmi{fmi}DoStep {compute['controller']:.0f} ns")
        if "ns_per_rk4_substep" in floor:
            log(f"  plant floor: one RK4 sub-step (rled_rk4, 4 RHS evaluations) {floor['ns_per_rk4_substep']:.0f} ns "
                f"({floor['ns_per_rhs_evaluation']:.0f} ns per RHS); plant DoStep / floor = "
                f"{compute_out['plant_dostep_over_floor']:.2f}")
        else:
            log(f"  plant floor: not measured ({floor.get('error')})")
        if "ns_per_step" in cfloor:
            log(f"  controller floor: the arithmetic of a held-input step (oya_observer_at, oya_advance) "
                f"{cfloor['ns_per_step']:.0f} ns; controller DoStep / floor = "
                f"{compute_out['controller_dostep_over_floor']:.2f}")
        else:
            log(f"  controller floor: not measured ({cfloor.get('error')})")
        try:
            versions = controller_fmi3_over_fmi2(beta, work, max(1, dostep_calls // 5))
            log(f"  controller fmi3DoStep / fmi2DoStep (held inputs, alternating, median of 5): "
                f"{versions['ns_fmi3']:.0f} / {versions['ns_fmi2']:.0f} ns = {versions['ratio']:.2f}")
        except Exception as exc:  # noqa: BLE001
            versions = {"error": str(exc)}
            log(f"  controller fmi3DoStep / fmi2DoStep: not measured ({exc})")
        compute_out["controller_fmi3_over_fmi2"] = versions
        end_to_end = run_end_to_end(paper_runs, work, only, log, fmi)
        convergence = run_convergence(work, log, fmi=fmi) if (not only or "newton_convergence" in only) else {}
        return {"machine": machine(),
                "setup": {"case": plan_c.name, "fmi": fmi, "beta": beta, "h": plan_c.h, "h_lim": plan_c.h_lim,
                          "steps": steps, "repetitions": reps, "coupling_ours": "gauss-seidel"},
                "us_per_step": results, "notes": notes, "fmu_compute": compute_out, "end_to_end": end_to_end,
                "newton_convergence": convergence}
    finally:
        shutil.rmtree(work, ignore_errors=True)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (as the other commands)
        sys.stderr.write(f"harness: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="python -m harness bench", description=__doc__.split("\n\n")[0].replace("``python -m harness bench``: the", "The"))
    p.add_argument("-o", "--out", default=str(DEFAULT_OUT), help="JSON output (default: results/bench.json)")
    p.add_argument("--steps", type=int, default=200_000, help="communication steps per repetition (default 200000)")
    p.add_argument("--reps", type=int, default=5,
                   help="repetitions per master (default 5; at least 5 for a median worth reading)")
    p.add_argument("--beta", type=float, default=2.0, help="beta of the benchmarked case (default 2)")
    p.add_argument("--fmi", type=int, choices=sorted(paths.DEFAULT_FMUS), default=2,
                   help="the FMI version of the FMUs benchmarked (dist/*.fmu or dist/*_fmi3.fmu; default 2)")
    p.add_argument("--only", help=f"comma-separated subset of "
                                  f"{', '.join(MASTERS + tuple(END_TO_END) + ('newton_convergence',))}, campaign "
                                  "(the campaign engine: harness/tools/campaign_bench.py; not in the default run), "
                                  f"{', '.join(bench_baseline.COMPARISONS)} or {bench_baseline.ONLY_ALL} (both; "
                                  "with --baseline)")
    p.add_argument("--baseline", metavar="REV|DIR",
                   help="also compare end to end with another revision, alternating ours / baseline on this "
                        "machine with this interpreter: the Newton paper (--paper-runs each, target ratio of "
                        "medians <= 0.75) and the campaign of --campaign-full samples (--campaign-runs each, "
                        "target <= 0.5, samples.csv compared across reruns). DIR: a checkout with its FMUs and "
                        "kernels built; REV: a git revision of this repository, checked out in a temporary "
                        "worktree, built with its own build modules (not its build.sh) and removed at the end")
    p.add_argument("--paper-runs", type=int, default=3, help="runs of each end-to-end paper, and of each side's Newton paper with --baseline "
                                                                "(default 3; 0: none)")
    p.add_argument("--dostep-calls", type=int, default=1_000_000,
                   help="DoStep calls of each FMU in the FMU compute timing (default 1000000)")
    p.add_argument("--campaign-samples", type=int, default=100,
                   help="samples (x 2 betas) of the campaign engine's scaling and overhead runs (--only campaign)")
    p.add_argument("--campaign-full", type=int, default=1000,
                   help="samples of the campaign acceptance run and of the --baseline campaign "
                        "(default 1000: 2000 runs; 0: none)")
    p.add_argument("--campaign-runs", type=int, default=2,
                   help="runs of each side's campaign with --baseline (default 2; 0: none)")
    p.add_argument("--campaign-T", type=float, metavar="SECONDS",
                   help="the horizon of the --baseline campaign's runs (default: the spec's, the paper's 5 s)")
    p.add_argument("--markdown", action="store_true",
                   help="print the results as one Markdown table (each figure, its same-run baseline, the ratio)")
    p.add_argument("--from", dest="from_json", metavar="FILE",
                   help="with --markdown: render this earlier run's JSON instead of running")
    a = p.parse_args(argv)
    if a.from_json:
        if not a.markdown:
            p.error("--from needs --markdown")
        try:
            earlier = json.loads(Path(a.from_json).read_text())
        except (OSError, ValueError) as exc:
            print(f"bench: cannot read {a.from_json}: {exc}", file=sys.stderr)
            return 2
        print(bench_markdown.render(earlier), end="")
        return 0
    only = [x for x in a.only.split(",") if x] if a.only else None
    names = set(bench_baseline.COMPARISONS) | {bench_baseline.ONLY_ALL}
    baseline_only = [x for x in only if x in names] if only else None
    if a.baseline is None and baseline_only:
        p.error(f"--only {','.join(baseline_only)} needs --baseline REV|DIR")
    if a.baseline is not None and only and not baseline_only:
        p.error(f"--baseline with --only {a.only} selects no comparison (add {bench_baseline.ONLY_ALL})")
    if a.campaign_T is not None and not a.campaign_T > 0:
        p.error(f"--campaign-T must be positive, got {a.campaign_T:g}")
    res: dict[str, Any] = {}
    if a.baseline is not None:
        try:
            res["baseline"] = bench_baseline.run_baseline(
                a.baseline, baseline_only, a.paper_runs, a.campaign_runs, a.campaign_full, a.campaign_T, a.fmi,
                lambda s: print(s, flush=True))
        except bench_baseline.BaselineError as exc:
            print(f"bench: {exc}", file=sys.stderr)
            return 2
        except RuntimeError as exc:
            print(f"bench: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("bench: interrupted", file=sys.stderr)
            return 130
        if only:   # the rest of the selection (none left: nothing else runs)
            only = [x for x in only if x not in names]
    if only and "campaign" in only:
        from harness.tools.campaign_bench import run_campaign_bench
        res["campaign"] = run_campaign_bench(a.campaign_samples, a.campaign_full, lambda s: print(s, flush=True))
        only = [x for x in only if x != "campaign"]
    if only is None or only:
        res.update(run_bench(a.steps, a.reps, a.beta, only, a.dostep_calls, paper_runs=a.paper_runs, fmi=a.fmi))
    if a.baseline is not None:
        res.setdefault("machine", machine())   # (when run_bench did not run)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"bench: {out}")
    if a.markdown:
        print()
        print(bench_markdown.render(res), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
