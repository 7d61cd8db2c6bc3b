"""Running the plant and controller FMUs in masters we did not write, and reference loops to
compare them with (tests/test_interop.py, tests/test_source_fmu.py, harness/tools/ssp.py).

Three coupling schemes of the same sampled-data loop (t_k = k h, zero-order hold; ``y`` the
plant's outputs q, q_dot, I_P, ``u`` the controller's u_P = g(x_c, q, I_P, q_d, q_d_dot), which
has direct feedthrough):

``gauss-seidel``  the harness (harness/coupling/explicit.py): read y(t_k), set it on the controller, read
                  u(t_k) = g(x_c(t_k), y(t_k)), set it on the plant, step both. No delay.
``jacobi``        libcosim's fixed-step algorithm: every FMU steps with the inputs it was given,
                  then every output is read, then transferred. The controller's output is read
                  after its step, with the inputs it stepped with, so the plant steps over
                  [t_k, t_k+1) with u = g(x_c(t_k), y(t_{k-1})): one step of delay on the
                  measurement. The current loop I_{k+1} = a I_k - b I_{k-1} (a = e^(-Rh/L),
                  b = (gamma_I/R)(1 - a)) is stable only for b < 1, i.e. h < (L/R) ln(gamma_I /
                  (gamma_I - R)) ~ L/gamma_I: about half of the Gauss-Seidel h_lim. The
                  master's coupling="jacobi" is this scheme.
``plant-first``   fmucontainer -sequential with the plant listed first: the plant steps with u,
                  its new outputs y(t_k+1) are passed on, the controller steps [t_k, t_k+1) with
                  y(t_k+1), and u is read after its step: u_k = g(x_c(t_k), y(t_k)), as in
                  Gauss-Seidel, but the controller integrates with the measurement at the END of
                  the step.

``loop(plan, scheme)`` runs any of them on the FMUs through fmpy (initialised by
harness.system.pair.initialise, so in the paper's order); ``run_libcosim`` couples them in libcosim
(libcosimpy) directly; ``build_container`` makes an fmucontainer FMU of the pair. Every run
returns rows ``ROW_COLUMNS`` at every communication point: y(t_k) and the u applied to the plant
over [t_k, t_k+1) (at t_n = T: the last u read).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.coupling import limits
from harness.system.plan import CasePlan
from harness.execution import case as case_run
from harness.system import layout
from harness.system import pair
from harness.system import paths
from harness.execution import planning
from harness.execution.scenario import Scenario, from_dict

ROW_COLUMNS = ("t", "q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]", "u_P[1]", "u_P[2]")
Y = ("q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]")
U = ("u_P[1]", "u_P[2]")
SCHEMES = ("gauss-seidel", "jacobi", "plant-first")
# connections (from, variable, to, variable), as in harness.system.pair.CONNECTIONS
CONNECTIONS = pair.CONNECTIONS
VENV_BIN = Path(sys.executable).parent


def constant_reference_scenario(q_tilde0_deg: list[float] = (5.0, -5.0), beta: float = 2.0, T: float = 0.02,
                                h: float | None = None, q_d0_deg: list[float] = (60.0, -45.0),
                                name: str = "interop") -> Scenario:
    """A one-case scenario whose reference is constant: the exponential trajectory with
    q_f = q_d(0) gives q_d(t) = q_d(0) exactly and q_d_dot(t) = 0 exactly, so a master that
    cannot drive the reference (SSP, a container without inputs) can hold it as start values."""
    raw: dict[str, Any] = {
        "name": name, "T": T, "betas": [beta],
        "cases": [{"name": "c", "q_tilde0_deg": list(q_tilde0_deg)}],
        "trajectory": {"type": "exponential", "q_d0_deg": list(q_d0_deg), "q_f_deg": list(q_d0_deg), "a": 2.0},
        "recording": {"max_rows": 1_000_000, "max_dt": 1e-3, "log_per_decade": 0},
    }
    if h is not None:
        raw["step"] = {"h": h}
    return from_dict(raw, "interop scenario")


def make_plan(scen: Scenario, plant: str | Path = paths.DEFAULT_PLANT,
              controller: str | Path = paths.DEFAULT_CONTROLLER, out_dir: str | Path | None = None,
              allow_unstable: bool = False) -> CasePlan:
    """The (single) case plan of a one-case scenario; with allow_unstable, h may exceed the
    Gauss-Seidel h_lim (never needed below: the comparisons run under both limits)."""
    if allow_unstable:
        scen = scen.with_overrides(allow_unstable=True)
    plans = planning.make_plans(scen, Path(out_dir or tempfile.gettempdir()), plant, controller)
    if len(plans) != 1:
        raise ValueError(f"expected a one-case scenario, got {len(plans)} cases")
    return plans[0]


@dataclass
class StartValues:
    """What another master must set so that it starts where the harness starts."""

    plant: dict[str, float]        # parameters (q0, overrides) and inputs (tau_dist)
    controller: dict[str, float]   # beta, overrides, u_bar = the plant's u_hold, and the constant reference
    h_lim: float
    gamma_I: float


def start_values(plan: CasePlan, hold_reference: bool = False) -> StartValues:
    """Initialise the pair once as the harness does, and return every value another master has
    to set: the plant's parameters, the controller's (with u_bar = u_hold read from the plant)
    and, for a constant reference, q_d = q_d(0), q_d_dot = 0 as the controller's input starts
    (with hold_reference, also for a reference that is not constant: then held at q_d(0))."""
    traj = plan.make_trajectory()
    qd, qdd = traj.evaluate(np.linspace(0.0, plan.T, 101))
    if not hold_reference and not (np.all(qd == qd[0]) and not np.any(qdd)):
        raise ValueError(f"{plan.name}: the reference is not constant; other masters here hold it constant")
    cp = pair.initialise(plan, "_sv")
    try:
        plant = {k: float(v) for k, v in plan.plant_overrides.items()}
        plant.update({"tau_dist[1]": float(plan.tau_dist[0]), "tau_dist[2]": float(plan.tau_dist[1])})
        ctrl = {k: float(v) for k, v in plan.controller_overrides.items()}
        ctrl.update({"u_bar[1]": float(cp.u_hold[0]), "u_bar[2]": float(cp.u_hold[1]),
                     "q_d[1]": float(qd[0][0]), "q_d[2]": float(qd[0][1]), "q_d_dot[1]": 0.0, "q_d_dot[2]": 0.0})
        return StartValues(plant, ctrl, limits.h_limit(cp.L, cp.R, cp.gamma_I), cp.gamma_I)
    finally:
        cp.free()


# ------------------------------------------------------------------------- reference loops (fmpy)

def loop(plan: CasePlan, scheme: str, clock: str = "harness") -> np.ndarray:
    """Run the plan's case in one of SCHEMES with plain fmpy calls; rows of ROW_COLUMNS, one per
    communication point 0 .. n. ``gauss-seidel`` is the harness's scheme (and must equal
    harness.execution.case.simulate bitwise: tests/test_interop.py checks it); the others are what
    other masters do. ``clock``: "harness" steps from t_k = k h by h; "ns" as libcosim does,
    t_k = (k h_ns) / 1e9 in double and h_k = t_{k+1} - t_k (libcosim counts integer nanoseconds
    and passes the difference of the converted times, which varies in the last bits)."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: one of {', '.join(SCHEMES)}, got {scheme!r}")
    if clock not in ("harness", "ns"):
        raise ValueError(f"clock: 'harness' or 'ns', got {clock!r}")
    cp = pair.initialise(plan, f"_{scheme}")
    P, C = cp.plant, cp.controller
    n, h = plan.n_steps, plan.h
    traj = plan.make_trajectory()
    ts = np.arange(n + 1, dtype=np.int64) * h
    if clock == "ns":
        ts = (np.arange(n + 1, dtype=np.int64) * h_ns(h)).astype(float) / 1e9
    hs = np.diff(ts) if clock == "ns" else np.full(n, h)
    qd, qdd = traj.evaluate(ts)
    vy, vu = P.vrs(Y), C.vrs(U)
    vcin, vpin = C.vrs(layout.CTRL_IN), P.vrs(U)
    ps, cs = P, C
    rows = np.empty((n + 1, len(ROW_COLUMNS)))
    rows[:, 0] = ts

    def cin(k: int, y: list[float]) -> list[float]:
        return [y[0], y[1], y[4], y[5], qd[k, 0], qd[k, 1], qdd[k, 0], qdd[k, 1]]

    try:
        y = ps.get_real(vy)
        u = cs.get_real(vu)            # after initialisation: g(x_c(0), y(0))
        for k in range(n + 1):
            t = float(ts[k])
            h = float(hs[k]) if k < n else 0.0
            if scheme == "gauss-seidel":
                y = ps.get_real(vy)
                cs.set_real(vcin, cin(k, y))
                u = cs.get_real(vu)
                rows[k, 1:7], rows[k, 7:9] = y, u
                if k == n:
                    break
                ps.set_real(vpin, u)
                cs.do_step(t, h)
                ps.do_step(t, h)
            elif scheme == "jacobi":
                rows[k, 1:7], rows[k, 7:9] = y, u
                if k == n:
                    break
                cs.set_real(vcin, cin(k, y))
                ps.set_real(vpin, u)
                cs.do_step(t, h)
                ps.do_step(t, h)
                y = ps.get_real(vy)
                u = cs.get_real(vu)
            else:  # plant-first
                rows[k, 1:7], rows[k, 7:9] = y, u
                if k == n:
                    break
                ps.set_real(vpin, u)
                ps.do_step(t, h)
                y = ps.get_real(vy)
                cs.set_real(vcin, cin(k + 1, y))
                cs.do_step(t, h)
                u = cs.get_real(vu)
    finally:
        cp.free()
    return rows


def harness_rows(plan: CasePlan, coupling: str = "gauss-seidel") -> tuple[np.ndarray, str]:
    """The harness master's own run of the plan, every step, as ROW_COLUMNS rows, and where the
    rows came from. Note: the master records u_P as computed at t_k, which in its Jacobi mode is
    not the u_P applied over [t_k, t_k+1): compare the plant's columns."""
    if coupling not in ("gauss-seidel", "jacobi"):
        raise ValueError(f"coupling: 'gauss-seidel' or 'jacobi', got {coupling!r}")
    if coupling != plan.coupling:
        plan = planning.prepare(CasePlan(**{**plan.as_dict(), "coupling": coupling}))
    sim = case_run.simulate(plan, record_every_step=True)
    return _from_csv_columns(sim.rows), f"harness.execution.case.simulate ({coupling})"


def _from_csv_columns(rec: np.ndarray) -> np.ndarray:
    from harness.output.results import COLUMNS
    idx = [COLUMNS.index(c) for c in ROW_COLUMNS]
    return rec[:, idx]


def max_rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    """max over columns (except t) of max|a - b| / max|b|: the agreement measure of the tests."""
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    out = 0.0
    for j in range(1, a.shape[1]):
        scale = float(np.max(np.abs(b[:, j]))) or 1.0
        out = max(out, float(np.max(np.abs(a[:, j] - b[:, j]))) / scale)
    return out


# ------------------------------------------------------------------------------------- libcosim

def quiet_libcosim() -> None:
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    log_output_level(CosimLogLevel.ERROR)


def h_ns(h: float) -> int:
    """libcosim counts time in integer nanoseconds: h must be a whole number of them."""
    n = round(h * 1e9)
    if n < 1 or abs(n * 1e-9 - h) > 1e-12 * h:
        raise ValueError(f"h = {h!r} s is not a whole number of nanoseconds (libcosim's time unit)")
    return n


def libcosim_rows(ex: Any, n: int, h: float) -> np.ndarray:
    """Step an execution with slaves 'plant' and 'controller' n times; ROW_COLUMNS rows."""
    from libcosimpy.CosimObserver import CosimObserver
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    p = ex.slave_index_from_instance_name("plant")
    c = ex.slave_index_from_instance_name("controller")
    vr = {s: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for s, i in (("plant", p), ("controller", c))}
    vy = [vr["plant"][n_] for n_ in Y]
    vu = [vr["controller"][n_] for n_ in U]
    rows = np.full((n + 1, len(ROW_COLUMNS)), np.nan)
    rows[:, 0] = np.arange(n + 1) * h
    # no ex.start(): that runs the execution in a background thread (cosim_execution_start);
    # step() initialises on its first call and returns after each step. The observer then
    # holds the values after the step; row 0 (the initial values) is left NaN.
    for k in range(1, n + 1):
        if not ex.step(1):
            raise RuntimeError(f"libcosim: step {k} failed")
        rows[k, 1:7] = obs.last_real_values(p, vy)
        rows[k, 7:9] = obs.last_real_values(c, vu)
    return rows


def run_libcosim(plan: CasePlan, sv: StartValues | None = None) -> np.ndarray:
    """The pair in libcosim's fixed-step (Jacobi) algorithm, connected and parameterised through
    the libcosimpy API (no SSP): ROW_COLUMNS rows at every step."""
    return libcosim_rows(libcosim_execution(plan, sv), plan.n_steps, plan.h)


def libcosim_execution(plan: CasePlan, sv: StartValues | None = None) -> Any:
    """run_libcosim's execution, set up (its FMUs loaded) and not yet stepped. Loading changes
    the process's working directory for a moment (libcosim's, like fmpy's), so executions are
    set up from one thread at a time; stepping them from several threads at once is safe."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimSlave import CosimLocalSlave
    quiet_libcosim()
    sv = sv or start_values(plan)
    ex = CosimExecution.from_step_size(step_size=h_ns(plan.h))
    p = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(plan.plant_path).resolve()), instance_name="plant"))
    c = ex.add_local_slave(CosimLocalSlave(fmu_path=str(Path(plan.controller_path).resolve()),
                                           instance_name="controller"))
    idx = {"plant": p, "controller": c}
    vr = {s: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for s, i in idx.items()}
    for s, vals in (("plant", sv.plant), ("controller", sv.controller)):
        for name, value in vals.items():
            if not ex.real_initial_value(idx[s], vr[s][name], float(value)):
                raise RuntimeError(f"libcosim: cannot set {s}.{name}")
    for a, va, b, vb in CONNECTIONS:
        if ex.connect_real_variables(idx[a], vr[a][va], idx[b], vr[b][vb]) != 0:  # C status: 0 = success
            raise RuntimeError(f"libcosim: cannot connect {a}.{va} -> {b}.{vb}")
    return ex


def run_libcosim_ssp(ssp_path: str | Path, plan: CasePlan) -> np.ndarray:
    """An SSP archive (harness/tools/ssp.py) run by libcosim's from_ssp_file at the plan's h."""
    from libcosimpy.CosimExecution import CosimExecution
    quiet_libcosim()
    ex = CosimExecution.from_ssp_file(str(ssp_path), step_size=h_ns(plan.h))
    return libcosim_rows(ex, plan.n_steps, plan.h)


# ------------------------------------------------------------------------ fmu-manipulation-toolbox

CONTAINER_Y = {"q[1]": "q_1", "q[2]": "q_2", "q_dot[1]": "q_dot_1", "q_dot[2]": "q_dot_2",
               "I_P[1]": "I_P_1", "I_P[2]": "I_P_2"}
CONTAINER_U = {"u_P[1]": "u_P_1", "u_P[2]": "u_P_2"}


def container_config(plan: CasePlan, sv: StartValues, plant_name: str, controller_name: str) -> dict[str, Any]:
    """fmucontainer's JSON: the plant first, then the controller (that is the stepping order of
    -sequential), the six connections, the start values, the outputs exposed."""
    return {
        "name": "rled_pair.fmu", "step_size": plan.h, "sequential": True,
        "auto_link": False, "auto_input": False, "auto_output": False, "auto_parameter": False,
        "fmu": [plant_name, controller_name],
        "link": [[plant_name if a == "plant" else controller_name, va,
                  plant_name if b == "plant" else controller_name, vb] for a, va, b, vb in CONNECTIONS],
        "output": [[plant_name, k, v] for k, v in CONTAINER_Y.items()]
                  + [[controller_name, k, v] for k, v in CONTAINER_U.items()],
        "start": [[plant_name, k, repr(v)] for k, v in sv.plant.items()]
                 + [[controller_name, k, repr(v)] for k, v in sv.controller.items()],
    }


def build_container(plan: CasePlan, work: str | Path, sv: StartValues | None = None) -> tuple[Path, str]:
    """Build rled_pair.fmu with `fmucontainer -sequential` in work/; (path, the tool's log)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    sv = sv or start_values(plan)
    pn, cn = "rled_plant.fmu", "oya_controller.fmu"
    shutil.copyfile(plan.plant_path, work / pn)
    shutil.copyfile(plan.controller_path, work / cn)
    cfg = work / "container.json"
    cfg.write_text(json.dumps(container_config(plan, sv, pn, cn), indent=1))
    exe = VENV_BIN / "fmucontainer"
    proc = subprocess.run([str(exe), "-container", cfg.name, "-fmu-directory", ".", "-sequential"],
                          cwd=work, capture_output=True, text=True, timeout=120)
    log = proc.stdout + proc.stderr
    out = work / "rled_pair.fmu"
    if proc.returncode != 0 or not out.is_file():
        raise RuntimeError(f"fmucontainer failed ({proc.returncode}): {log.strip()[-2000:]}")
    return out, log


def run_container(fmu: str | Path, plan: CasePlan) -> np.ndarray:
    """Simulate the container FMU with fmpy at the plan's h (one container step per
    communication step); ROW_COLUMNS rows at every step."""
    from fmpy import simulate_fmu
    names = list(CONTAINER_Y.values()) + list(CONTAINER_U.values())
    res = simulate_fmu(str(fmu), stop_time=plan.T, step_size=plan.h, output_interval=plan.h,
                       output=names, fmi_type="CoSimulation")
    rows = np.empty((len(res), len(ROW_COLUMNS)))
    rows[:, 0] = res["time"]
    for j, n_ in enumerate(names):
        rows[:, 1 + j] = res[n_]
    return rows
