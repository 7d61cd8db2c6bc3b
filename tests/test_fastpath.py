"""The C stepping kernel (harness/kernel/fastloop.c via harness/fastloop.py) against the pure
Python reference loop of harness/master.py: bitwise identical block buffers and results, the
same errors (time, call, message); and the Jacobi coupling mode and its step limit.
No timings are asserted here (see python -m harness bench)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from harness import fastloop, master, scenario


def _plan(tmp_path: Path, loop: str, coupling: str = "gauss-seidel", **kw) -> master.CasePlan:
    d = {"T": 0.004, "betas": [2.0], "cases": [{"name": "caption", "q_tilde0_deg": [5.0, -5.0]}]}
    d.update(kw)
    (plan,) = master.make_plans(scenario.from_dict(d), tmp_path, master.DEFAULT_PLANT, master.DEFAULT_CONTROLLER,
                                coupling=coupling, loop=loop)
    return plan


def _blocks(plan: master.CasePlan):
    """(every raw block buffer with its failure, rows, extrema or the error) of one run."""
    blocks = []
    cp = master.initialise(plan, "_t")
    try:
        try:
            rows, ex = master._loop(plan, cp, None, plan.stride, master.log_indices(plan.n_steps, plan.log_per_decade),
                                    block_hook=lambda k0, b, f: blocks.append((k0, b, f)))
            out = (rows, ex)
        except master.MasterError as exc:
            out = (type(exc), str(exc))
    finally:
        cp.free()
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
    a = master.simulate(_plan(tmp_path, "python", T=0.002, betas=[4.0]))
    b = master.simulate(_plan(tmp_path, "c", T=0.002, betas=[4.0]))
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
    assert issubclass(exc_type, master.RunError), msg
    if exc_type is master.RunError:
        assert "the plant FMU's fmi2DoStep returned Error at t = " in msg and "the step is refused" in msg
        assert py[0][-1][2] is not None and py[0][-1][2][1] == 5   # call 5: the plant's fmi2DoStep
    else:
        assert "diverged at t = " in msg


@pytest.mark.parametrize("block", [500, 1032, 2063])
def test_error_in_a_later_block(tmp_path, monkeypatch, block):
    """The FMU error at step 2063 (see above) with smaller blocks: in a later block, as the
    last full row of a block and as its first row."""
    monkeypatch.setattr(master, "BLOCK", block)
    extra = {**UNSTABLE, "T": 0.2, "step": {"h_fraction": 1.003, "allow_unstable": True}}
    py = _blocks(_plan(tmp_path, "python", **extra))
    c = _blocks(_plan(tmp_path, "c", **extra))
    _same(py, c)
    exc_type, msg = c[1]
    step = int(msg.split("(step ")[1].split(")")[0])
    assert exc_type is master.RunError and step == 2063 and c[0][-1][0] > 0, msg


def test_kernel_builds_with_the_warnings_as_errors(tmp_path):
    lib = fastloop.build(tmp_path / "libfastloop.so")
    assert lib.is_file()
    assert {"-O2", "-Wall", "-Wextra", "-Werror"} <= set(fastloop.CFLAGS)


def test_bad_loop_and_coupling_names(tmp_path):
    with pytest.raises(master.InputError, match="loop"):
        _plan(tmp_path, "fortran")
    with pytest.raises(master.InputError, match="coupling"):
        _plan(tmp_path, "c", "implicit-euler")


# ---------------------------------------------------------------------------------- Jacobi

def test_jacobi_limit_is_where_the_two_step_recursion_loses_stability():
    """I_{k+1} = a I_k - b I_{k-1}: the spectral radius crosses 1 at h_limit_jacobi, about half
    of the Gauss-Seidel limit for gamma_I >> R."""
    L, R = 5.2e-3 * 1.2, 1.0 * 1.2
    for gI in (50.0, 400.0, 5000.0):
        hj = master.h_limit_jacobi([L], [R], gI)

        def radius(h: float) -> float:
            a = math.exp(-R * h / L)
            b = gI / R * (1 - a)
            return max(abs(np.roots([1.0, -a, b])))
        assert radius(0.999 * hj) < 1.0 < radius(1.001 * hj)
        ratio = hj / master.h_limit([L], [R], gI)
        assert 0.5 < ratio < 0.5 + R / gI
    assert master.h_limit_jacobi([L], [R], 0.5 * R) == math.inf


def test_jacobi_default_step_and_refusal(tmp_path):
    gs = _plan(tmp_path, "c", T=1e-4)
    j = _plan(tmp_path, "c", "jacobi", T=1e-4)
    assert j.coupling == "jacobi" and 0.49 < j.h_lim / gs.h_lim < 0.51
    assert j.h <= 0.5 * j.h_lim and j.h > 0.49 * j.h_lim
    with pytest.raises(master.InputError, match="Jacobi") as e:
        _plan(tmp_path, "c", "jacobi", T=1e-4, step={"h": 0.75 * gs.h_lim})
    assert f"{j.h_lim:.6g}" in str(e.value)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_jacobi_stable_below_and_divergent_above_its_limit(tmp_path, loop):
    ok = master.simulate(_plan(tmp_path, loop, "jacobi", T=0.02, step={"h_fraction": 0.95}))
    assert ok.summary["extrema"]["max_q_tilde_norm_deg"] < 10
    with pytest.raises(master.DivergenceError, match="diverged"):
        master.simulate(_plan(tmp_path, loop, "jacobi", T=0.02,
                              step={"h_fraction": 1.05, "allow_unstable": True}))


def test_jacobi_feeds_the_plant_the_previous_u(tmp_path):
    """By hand with the master's own initialised pair, libcosim's scheme: at t_k the plant gets the
    controller's u_P read before its inputs change (its state at t_k, its inputs of t_{k-1})."""
    plan = _plan(tmp_path, "c", "jacobi", T=1e-5)
    sim = master.simulate(plan, record_every_step=True)
    from harness.results import COLUMNS
    col = {c: i for i, c in enumerate(COLUMNS)}
    cp = master.initialise(plan, "_hand")
    try:
        P, C = cp.plant, cp.controller
        traj = plan.make_trajectory()
        for k in range(plan.n_steps + 1):
            t = k * plan.h
            y = dict(zip(master.PLANT_OUT, P.get(list(master.PLANT_OUT))))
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
