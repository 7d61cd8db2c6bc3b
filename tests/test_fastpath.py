"""The C stepping kernel (harness/coupling/kernels/fastloop.c via harness/coupling/kernels/fastloop.py) against the pure
Python reference loop of harness/coupling/explicit.py: bitwise identical block buffers and results, the
same errors (time, call, message); and the Jacobi coupling mode and its step limit.
No timings are asserted here (see python -m harness bench)."""
from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np
import pytest

from harness.coupling import limits
from harness.coupling.kernels import build as kernel_build, fastloop
from harness.system.plan import CasePlan
from harness.execution import case as case_run
from harness.system import errors
from harness.coupling import explicit
from harness.system import layout
from harness.system import pair
from harness.system import paths
from harness.execution import planning
from harness.execution import scenario


def _plan(tmp_path: Path, loop: str, coupling: str = "gauss-seidel", **kw) -> CasePlan:
    d = {"T": 0.004, "betas": [2.0], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}]}
    d.update(kw)
    (plan,) = planning.make_plans(scenario.from_dict(d), tmp_path, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER,
                                coupling=coupling, loop=loop)
    return plan


def _blocks(plan: CasePlan):
    """(every raw block buffer with its failure, rows, extrema or the error) of one run."""
    blocks = []
    try:
        sim = case_run.simulate(plan, block_hook=lambda k0, b, f: blocks.append((k0, b, f)))
        ex = {k: v for k, v in sim.summary["extrema"].items()}
        out = (sim.rows, ex)
    except errors.MasterError as exc:
        out = (type(exc), str(exc))
    return blocks, out


def _same(a, b) -> None:
    (ba, oa), (bb, ob) = a, b
    assert len(ba) == len(bb) and ba
    for (k0a, xa, fa), (k0b, xb, fb) in zip(ba, bb):
        assert k0a == k0b and fa == fb
        # bitwise: the same bytes (NaN-safe), not merely close
        assert xa.tobytes() == xb.tobytes(), f"block at k0 = {k0a} differs"
    if isinstance(oa[0], type):
        assert oa == ob
    else:
        assert oa[0].tobytes() == ob[0].tobytes()
        assert oa[1] == ob[1]


@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("beta,T", [(2.0, 0.045), (10.0, 0.004)])
def test_c_kernel_equals_python_loop_bitwise(tmp_path, beta, T, coupling):
    """Several blocks (BLOCK = 8192 steps), the final point, the decimation and the extrema."""
    py = _blocks(_plan(tmp_path, "python", coupling, T=T, betas=[beta]))
    c = _blocks(_plan(tmp_path, "c", coupling, T=T, betas=[beta]))
    assert len(py[0]) >= 2
    _same(py, c)


def test_simulate_summaries_equal(tmp_path):
    a = case_run.simulate(_plan(tmp_path, "python", T=0.002, betas=[4.0]))
    b = case_run.simulate(_plan(tmp_path, "c", T=0.002, betas=[4.0]))
    assert a.rows.tobytes() == b.rows.tobytes()
    assert a.summary["extrema"] == b.summary["extrema"]
    assert (a.summary["loop"], b.summary["loop"]) == ("python", "c")


UNSTABLE = {"step": {"h_fraction": 1.2, "allow_unstable": True},
            "divergence": {"max_abs_I_P": 1e300, "max_abs_u_P": 1e300, "max_abs_q": 1e300, "scale_factor": 1}}


@pytest.mark.parametrize("extra", [
    # the plant's fmi2DoStep returns fmi2Error (its own runaway check) inside the first block
    dict(UNSTABLE),
    # ... and inside a later block (k0 > 0): a barely unstable step grows slowly
    {**UNSTABLE, "T": 0.2, "step": {"h_fraction": 1.003, "allow_unstable": True}},
    # the master's divergence check (runaway current) instead of an FMU error
    {"step": {"h_fraction": 1.05, "allow_unstable": True}},
])
def test_errors_reported_the_same_way(tmp_path, extra):
    py = _blocks(_plan(tmp_path, "python", **extra))
    c = _blocks(_plan(tmp_path, "c", **extra))
    _same(py, c)
    exc_type, msg = py[1]
    assert issubclass(exc_type, errors.RunError), msg
    if exc_type is errors.RunError:
        assert "the plant FMU's fmi2DoStep returned Error at t = " in msg and "the step is refused" in msg
        assert py[0][-1][2] is not None and py[0][-1][2][1] == 5   # call 5: the plant's fmi2DoStep
    else:
        assert "diverged at t = " in msg


@pytest.mark.parametrize("block", [500, 1032, 2063])
def test_error_in_a_later_block(tmp_path, monkeypatch, block):
    """The FMU error at step 2063 (see above) with smaller blocks: in a later block, as the
    last full row of a block and as its first row."""
    monkeypatch.setattr(explicit, "BLOCK", block)
    extra = {**UNSTABLE, "T": 0.2, "step": {"h_fraction": 1.003, "allow_unstable": True}}
    py = _blocks(_plan(tmp_path, "python", **extra))
    c = _blocks(_plan(tmp_path, "c", **extra))
    _same(py, c)
    exc_type, msg = c[1]
    step = int(msg.split("(step ")[1].split(")")[0])
    assert exc_type is errors.RunError and step == 2063 and c[0][-1][0] > 0, msg


def test_kernel_builds_with_the_warnings_as_errors(tmp_path):
    lib = kernel_build.build("fastloop", tmp_path / "libfastloop.so")
    assert lib.is_file()
    assert {"-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off"} <= set(kernel_build.CFLAGS)


# ------------------------------------------------- what the kernel computes beside the FMI calls

def _nan_reference_at(monkeypatch, t_bad: float) -> None:
    """The exponential trajectory gives q_d[1] = NaN at t_bad (in evaluate() and in
    explicit.reference_rows alike, both of which go through its formula)."""
    from harness.system import trajectory
    orig = trajectory.ExponentialTrajectory.formula

    def formula(self, t, exp, q0, q_f):
        qd, qdd = orig(self, t, exp, q0, q_f)
        qd = qd.copy()
        if t.shape[1] == 1 and qd.shape[1] == 2:   # evaluate(): t a column, q_d (len, 2)
            qd[t[:, 0] == t_bad, 0] = np.nan
        else:                                     # explicit.reference_rows: t a row, q_d (2, len)
            qd[0, t[0] == t_bad] = np.nan
        return qd, qdd
    monkeypatch.setattr(trajectory.ExponentialTrajectory, "formula", formula)


@pytest.mark.parametrize("h,sizes", [(4.9024e-6, [1, 2, 7, 8192]), (3.876e-7, [5, 4097]), (1e-3, [3, 1000])])
def test_reference_rows_are_evaluate_bitwise(tmp_path, h, sizes):
    """explicit.reference_rows (the C path's reference, (2, m) rows) is traj.evaluate transposed, bitwise:
    the exponential trajectory at block times near 0 and far out, and a CSV spline (evaluate)."""
    from harness.system import trajectory
    csv = tmp_path / "traj.csv"
    csv.write_text("t,q_d[1],q_d[2]\n0,1.0,-0.5\n0.3,1.2,-0.4\n0.7,0.9,-0.45\n1.1,1.0,-0.5\n")
    trajs = [_plan(tmp_path, "c").make_trajectory(),
             trajectory.from_spec({"type": "exponential", "q_d0_deg": [12.5, -7.0], "q_f_deg": [-30.0, 44.4], "a": 3.7}),
             trajectory.from_spec({"type": "csv", "path": str(csv)})]
    for tr in trajs:
        for m in sizes:
            for k0 in (0, 8192, 12_345_678):
                ts = np.arange(k0, k0 + m, dtype=np.int64) * h
                qd, qdd = tr.evaluate(ts)
                rd, rdd = explicit.reference_rows(tr, ts)
                assert rd.shape == rdd.shape == (2, m) and rd.flags.c_contiguous and rdd.flags.c_contiguous
                assert rd.tobytes() == np.ascontiguousarray(qd.T).tobytes()
                assert rdd.tobytes() == np.ascontiguousarray(qdd.T).tobytes()


def _kernel_run(plan: CasePlan, ref_hook=None):
    """The kernel's fl_block_stats over a whole run by hand, every block's buffer and statistics."""
    cp = pair.initialise(plan, "_k")
    out = []
    try:
        P, C = cp.plant, cp.controller
        N = min(explicit.BLOCK, plan.n_steps + 1)
        k = fastloop.Kernel(P, C, (P.vrs(layout.PLANT_OUT), C.vrs(layout.CTRL_IN),
                                               C.vrs(layout.CTRL_OUT), P.vrs(layout.PLANT_IN)),
                            layout.W, (layout.OFF_PLANT_OUT, layout.OFF_CTRL_IN, layout.OFF_CTRL_OUT, 0), plan.h,
                            plan.coupling == "jacobi")
        I = layout.BUF
        k.with_stats(I["q_d[1]"], (I["q[1]"], I["q[2]"]), (I["q_d[1]"], I["q_d[2]"]), N)
        buf = np.full((N, layout.W), -7.0)
        traj = plan.make_trajectory()
        k0, n = 0, plan.n_steps
        while k0 <= n:
            k1 = min(k0 + N, n + 1)
            m = k1 - k0
            qd, qdd = explicit.reference_rows(traj, np.arange(k0, k1, dtype=np.int64) * plan.h)
            if ref_hook is not None:
                qd, qdd = ref_hook(k0, qd.copy(), qdd.copy())
            r = k.block_stats(k0, m, m if k1 <= n else m - 1, buf.ctypes.data, qd.ctypes.data, qdd.ctypes.data, m)
            st = k.stats
            out.append((k0, buf[:m].copy(), qd, qdd, np.array(k.amax[:]), np.array(k.nrm[:m]), float(st.max_nrm),
                        int(st.j_max), int(st.rows), None if r is None else (int(r.j), int(r.call))))
            if r is not None:
                break
            k0 = k1
    finally:
        cp.free()
    return out


def _check_stats(blocks) -> None:
    """Each block's kernel statistics against numpy on the same buffer (what the Python loop does)."""
    I = layout.BUF
    for k0, blk, qd, qdd, amax, nrm, max_nrm, j_max, rows, failed in blocks:
        m = blk.shape[0]
        assert rows == (m if failed is None else failed[0])
        # the reference columns: every row, also the rows after a failure
        assert blk[:, I["q_d[1]"]:I["q_d[1]"] + 2].tobytes() == np.ascontiguousarray(qd.T).tobytes()
        assert blk[:, I["q_d_dot[1]"]:I["q_d_dot[1]"] + 2].tobytes() == np.ascontiguousarray(qdd.T).tobytes()
        ref_amax = np.abs(blk[:rows]).max(axis=0) if rows else np.zeros(layout.W)
        assert np.array_equal(np.isnan(amax), np.isnan(ref_amax))
        ok = ~np.isnan(ref_amax)
        assert amax[ok].tobytes() == ref_amax[ok].tobytes()
        e1 = blk[:rows, I["q[1]"]] - blk[:rows, I["q_d[1]"]]
        e2 = blk[:rows, I["q[2]"]] - blk[:rows, I["q_d[2]"]]
        ref_nrm = np.sqrt(e1 * e1 + e2 * e2)
        assert nrm[:rows].tobytes() == ref_nrm.tobytes()
        if rows:
            assert j_max == int(np.argmax(ref_nrm))
            assert np.array(max_nrm).tobytes() == ref_nrm[j_max].tobytes()
        else:
            assert j_max == -1


@pytest.mark.parametrize("coupling", ["gauss-seidel", "jacobi"])
def test_kernel_statistics_are_numpys(tmp_path, coupling):
    """fl_block_stats' abs-maxima, ||q_tilde|| per row and its argmax are numpy's, bitwise, over
    several blocks and the final point."""
    blocks = _kernel_run(_plan(tmp_path, "c", coupling, T=0.045))
    assert len(blocks) >= 2 and blocks[-1][-1] is None
    _check_stats(blocks)


class _FakeFmu:
    """Stands in for an FMI 2.0 harness.system.fmu.Fmu: fmi2GetReal/SetReal/DoStep (the roles get, set,
    step) as ctypes callbacks that write scripted rows (plant: columns 0..5, controller: 10..13 of
    row k) and count the steps."""

    fmi = 2

    GETSET = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t,
                              ctypes.POINTER(ctypes.c_double))
    DOSTEP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)

    def __init__(self, script: np.ndarray, cols: list[int], fail_step: int | None = None) -> None:
        self.k = 0

        def get(c, vr, nvr, value):
            for i, col in enumerate(cols[:nvr]):
                value[i] = script[self.k, col]
            return 0

        def step(c, t, h, flag):
            if self.k == fail_step:
                return 3
            self.k += 1
            return 0
        self._f = [self.GETSET(get), self.GETSET(lambda c, vr, nvr, value: 0), self.DOSTEP(step)]
        self.functions = dict(zip(("get", "set", "step"), self._f))

    def component_address(self) -> int:
        return 1

    def function_address(self, role: str) -> int:
        return ctypes.cast(self.functions[role], ctypes.c_void_p).value


@pytest.mark.parametrize("fail_step", [None, 5, 0])
def test_kernel_statistics_with_nan_inf_and_ties(fail_step):
    """The kernel's statistics on scripted FMU outputs: NaN (the maxima become NaN; the argmax is
    the first NaN row, as np.argmax), inf, -0.0, ties of ||q_tilde|| (the first row), and a
    failing step (statistics over the rows before it; the reference still in every row)."""
    W, I = layout.W, layout.BUF
    m = 12
    script = np.arange(m * W, dtype=float).reshape(m, W) * 0.01 - 0.5
    script[:, I["q[1]"]] = 0.5    # q - q_d ties ...
    script[:, I["q[2]"]] = -0.25
    script[2, 0] = -0.0
    script[3, I["I_P[1]"]] = -np.inf
    script[7, I["u_P[2]"]] = np.nan
    script[8, I["q[1]"]] = np.nan    # ||q_tilde|| NaN from row 8
    script[9, I["q[2]"]] = np.inf
    qd = np.array([np.full(m, 0.25), np.full(m, 0.5)])
    qd[0, 4:6] = -1.0                 # ... and a tie of the maximum at rows 4, 5
    qdd = np.arange(2 * m, dtype=float).reshape(2, m)
    for stop in (m, 6):               # with and without the NaN rows
        plant = _FakeFmu(script, list(range(6)), fail_step)
        ctrl = _FakeFmu(script, list(range(10, 14)))
        k = fastloop.Kernel(plant, ctrl, ([0] * 6, [0] * 8, [0] * 4, [0] * 2), W,
                            (layout.OFF_PLANT_OUT, layout.OFF_CTRL_IN, layout.OFF_CTRL_OUT, 0), 1e-3, False)
        k.with_stats(I["q_d[1]"], (I["q[1]"], I["q[2]"]), (I["q_d[1]"], I["q_d[2]"]), m)
        buf = np.full((m, W), 3.0)
        r = k.block_stats(0, stop, stop - 1, buf.ctypes.data, qd.ctypes.data, qdd.ctypes.data, m)
        failed = None if r is None else (int(r.j), int(r.call))
        assert failed == (None if fail_step is None or fail_step >= stop - 1 else (fail_step, 5))
        st = k.stats
        _check_stats([(0, buf[:stop], qd[:, :stop], qdd[:, :stop], np.array(k.amax[:]), np.array(k.nrm[:stop]),
                       float(st.max_nrm), int(st.j_max), int(st.rows), failed)])
        if failed is None:
            assert int(st.j_max) == (8 if stop == m else 4)
            assert np.isnan(k.amax[I["u_P[2]"]]) == (stop == m) and k.amax[I["I_P[1]"]] == np.inf


@pytest.mark.parametrize("t_step", [37, 8192 + 500])
def test_nan_divergence_reported_the_same_way(tmp_path, monkeypatch, t_step):
    """A NaN reference at one step (first block, later block): the C path (kernel maxima) and the
    Python loop (numpy maxima) stop with the same error at the same step and time."""
    probe = _plan(tmp_path, "c", T=0.045)
    _nan_reference_at(monkeypatch, t_step * probe.h)
    py = _blocks(_plan(tmp_path, "python", T=0.045))
    c = _blocks(_plan(tmp_path, "c", T=0.045))
    _same(py, c)
    exc_type, msg = c[1]
    assert issubclass(exc_type, errors.RunError), msg
    assert f"(step {t_step})" in msg, msg


def test_bare_loop_with_the_reference_makes_the_masters_calls(tmp_path):
    """The bench's plain C loop (fl_bare_ref) given the master's reference drives the FMUs exactly
    as the master does: the plant's outputs after n steps are the master's last row, bitwise."""
    plan = _plan(tmp_path, "c", T=0.002)
    sim = case_run.simulate(plan, record_every_step=True)
    cp = pair.initialise(plan, "_bare")
    try:
        P, C = cp.plant, cp.controller
        k = fastloop.Kernel(P, C, (P.vrs(layout.PLANT_OUT), C.vrs(layout.CTRL_IN),
                                               C.vrs(layout.CTRL_OUT), P.vrs(layout.PLANT_IN)),
                            layout.W, (layout.OFF_PLANT_OUT, layout.OFF_CTRL_IN, layout.OFF_CTRL_OUT, 0), plan.h, False)
        n = plan.n_steps
        qd, qdd = explicit.reference_rows(plan.make_trajectory(), np.arange(n, dtype=np.int64) * plan.h)
        assert k.bare(0, n, (qd.ctypes.data, qdd.ctypes.data, n, layout.BUF["q_d[1]"])) is None
        y = P.get(list(layout.PLANT_OUT))
    finally:
        cp.free()
    from harness.output.results import COLUMNS
    last = sim.rows[-1]
    assert [last[COLUMNS.index(c)] for c in layout.PLANT_OUT] == list(y)


def test_bad_loop_and_coupling_names(tmp_path):
    with pytest.raises(errors.InputError, match="loop"):
        _plan(tmp_path, "fortran")
    with pytest.raises(errors.InputError, match="coupling"):
        _plan(tmp_path, "c", "implicit-euler")


# ---------------------------------------------------------------------------------- Jacobi

def test_jacobi_limit_is_where_the_two_step_recursion_loses_stability():
    """I_{k+1} = a I_k - b I_{k-1}: the spectral radius crosses 1 at h_limit_jacobi, about half
    of the Gauss-Seidel limit for gamma_I >> R."""
    L, R = 5.2e-3 * 1.2, 1.0 * 1.2
    for gI in (50.0, 400.0, 5000.0):
        hj = limits.h_limit_jacobi([L], [R], gI)

        def radius(h: float) -> float:
            a = math.exp(-R * h / L)
            b = gI / R * (1 - a)
            return max(abs(np.roots([1.0, -a, b])))
        assert radius(0.999 * hj) < 1.0 < radius(1.001 * hj)
        ratio = hj / limits.h_limit([L], [R], gI)
        assert 0.5 < ratio < 0.5 + R / gI
    assert limits.h_limit_jacobi([L], [R], 0.5 * R) == math.inf


def test_jacobi_default_step_and_refusal(tmp_path):
    gs = _plan(tmp_path, "c", T=1e-4)
    j = _plan(tmp_path, "c", "jacobi", T=1e-4)
    assert j.coupling == "jacobi" and 0.49 < j.h_lim / gs.h_lim < 0.51
    assert j.h <= 0.5 * j.h_lim and j.h > 0.49 * j.h_lim
    with pytest.raises(errors.InputError, match="Jacobi") as e:
        _plan(tmp_path, "c", "jacobi", T=1e-4, step={"h": 0.75 * gs.h_lim})
    assert f"{j.h_lim:.6g}" in str(e.value)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_jacobi_stable_below_and_divergent_above_its_limit(tmp_path, loop):
    ok = case_run.simulate(_plan(tmp_path, loop, "jacobi", T=0.02, step={"h_fraction": 0.95}))
    assert ok.summary["extrema"]["max_q_tilde_norm_deg"] < 10
    with pytest.raises(errors.DivergenceError, match="diverged"):
        case_run.simulate(_plan(tmp_path, loop, "jacobi", T=0.02,
                              step={"h_fraction": 1.05, "allow_unstable": True}))


def test_jacobi_feeds_the_plant_the_previous_u(tmp_path):
    """By hand with the master's own initialised pair, libcosim's scheme: at t_k the plant gets the
    controller's u_P read before its inputs change (its state at t_k, its inputs of t_{k-1})."""
    plan = _plan(tmp_path, "c", "jacobi", T=1e-5)
    sim = case_run.simulate(plan, record_every_step=True)
    from harness.output.results import COLUMNS
    col = {c: i for i, c in enumerate(COLUMNS)}
    cp = pair.initialise(plan, "_hand")
    try:
        P, C = cp.plant, cp.controller
        traj = plan.make_trajectory()
        for k in range(plan.n_steps + 1):
            t = k * plan.h
            y = dict(zip(layout.PLANT_OUT, P.get(list(layout.PLANT_OUT))))
            late = C.get(["u_P[1]", "u_P[2]"])  # before the new inputs
            qd, qdd = traj(t)
            C.set({"q[1]": y["q[1]"], "q[2]": y["q[2]"], "I_P[1]": y["I_P[1]"], "I_P[2]": y["I_P[2]"],
                   "q_d[1]": qd[0], "q_d[2]": qd[1], "q_d_dot[1]": qdd[0], "q_d_dot[2]": qdd[1]})
            u = C.get(["u_P[1]", "u_P[2]"])
            row = sim.rows[k]
            assert row[col["q[1]"]] == y["q[1]"] and row[col["I_P[2]"]] == y["I_P[2]"]
            assert row[col["u_P[1]"]] == u[0] and row[col["u_P[2]"]] == u[1]
            if k == 0:
                assert late == u  # at t_0 the inputs of t_0 were set at initialisation
            if k == plan.n_steps:
                break
            P.set({"u_P[1]": late[0], "u_P[2]": late[1]})
            C.slave.doStep(t, plan.h)
            P.slave.doStep(t, plan.h)
    finally:
        cp.free()
