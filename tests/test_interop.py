"""The FMUs in masters we did not write: fmu-manipulation-toolbox's container FMU run by fmpy,
libcosim (libcosimpy) directly and from the SSP archive of harness/tools/ssp.py; each against the
harness's loop in the SAME coupling scheme (harness/tools/interop.py explains the three schemes).

Every run here holds the reference constant (exponential trajectory with q_f = q_d(0): q_d(t)
= q_d(0) and q_d_dot = 0 exactly): SSP has no signal source, the container exposes no inputs.
(fmutool -check of both FMUs is in test_fmi_conformance.py.)
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

from harness import cli
from harness.coupling import limits
from harness.tools import interop
from harness.system.plan import CasePlan
from harness.execution import case as case_run
from harness.system import pair
from harness.system import paths
from harness.tools import ssp

SSD = "{http://ssp-standard.org/SSP1/SystemStructureDescription}"
SSV = "{http://ssp-standard.org/SSP1/SystemStructureParameterValues}"


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("interop")


@pytest.fixture(scope="module")
def gs_plan(work):
    """beta = 2, q_tilde(0) = [5, -5] deg, T = 0.02 s at the harness's default h = 0.5 h_lim
    (4.9 us, 4080 steps)."""
    return interop.make_plan(interop.constant_reference_scenario(T=0.02), out_dir=work)


@pytest.fixture(scope="module")
def jacobi_plan(work):
    """The same case at h = 2 us = 0.204 h_lim (a whole number of nanoseconds for libcosim, and
    below the Jacobi limit ~ 0.5 h_lim): 10,000 steps."""
    return interop.make_plan(interop.constant_reference_scenario(T=0.02, h=2e-6), out_dir=work)


def test_the_reference_is_constant_and_start_values_are_the_harness_s(gs_plan):
    traj = gs_plan.make_trajectory()
    qd, qdd = traj.evaluate(np.arange(gs_plan.n_steps + 1) * gs_plan.h)
    assert np.all(qd == qd[0]) and not np.any(qdd)
    sv = interop.start_values(gs_plan)
    sim = case_run.simulate(gs_plan)
    assert [sv.controller["u_bar[1]"], sv.controller["u_bar[2]"]] == sim.summary["u_bar"]
    assert [sv.plant["q0[1]"], sv.plant["q0[2]"]] == gs_plan.q0
    assert sv.controller["beta"] == 2.0 and sv.controller["q_d_dot[1]"] == 0.0


def test_reference_gauss_seidel_loop_is_the_harness_bitwise(gs_plan):
    """interop.loop, the comparison loops' machinery, in the harness's scheme gives exactly the
    numbers of harness.execution.case.simulate: so the other schemes below differ ONLY by their scheme."""
    rows, src = interop.harness_rows(gs_plan)
    assert "gauss-seidel" in src
    assert np.array_equal(interop.loop(gs_plan, "gauss-seidel"), rows)


def test_container_sequential_is_the_plant_first_scheme_bitwise(gs_plan, work):
    """fmucontainer -sequential (plant listed first) with the six connections and u_bar, q0,
    the reference as start values, at the harness's own h = 4.9 us (accepted as the container's
    step), simulated by fmpy: EXACTLY the plant-first scheme (plant steps, its new outputs go to
    the controller, which then steps), bitwise at every step. That is not the harness's
    Gauss-Seidel order (the controller integrates with y(t_k+1) instead of y(t_k)): the two
    agree to the coupling error only (0.1 % .. 5 %, mostly in the first microseconds' u_P)."""
    fmu, _ = interop.build_container(gs_plan, work / "container")
    with zipfile.ZipFile(fmu) as z:
        txt = z.read("resources/container.txt").decode().splitlines()
    flags = txt[txt.index("# Container flags <MT> <Profiling> <Sequential>") + 1]
    assert flags.split() == ["0", "0", "1"]                                # sequential, no threads
    assert float(txt[txt.index("# Internal time step in seconds") + 1]) == gs_plan.h  # 4.9 us
    rows = interop.run_container(fmu, gs_plan)
    assert rows.shape == (gs_plan.n_steps + 1, len(interop.ROW_COLUMNS))
    assert np.max(np.abs(rows[:, 0] - np.arange(gs_plan.n_steps + 1) * gs_plan.h)) < 1e-15
    ref = interop.loop(gs_plan, "plant-first")
    assert np.array_equal(rows[:, 1:], ref[:, 1:])
    harness_rows, _ = interop.harness_rows(gs_plan)
    d = interop.max_rel_diff(rows, harness_rows)
    assert 1e-6 < d < 0.05, d


def test_libcosim_direct_matches_the_jacobi_run(jacobi_plan):
    """libcosimpy API (two local slaves, six connect_real_variables, initial values): libcosim's
    fixed-step algorithm is Jacobi, the plant stepping over [t_k, t_k+1) with the u_P read after
    the controller's previous step, g(x_c(t_k), y(t_k-1)). Bitwise equal to interop.loop's
    Jacobi scheme on libcosim's clock (integer ns: h_k = t_k+1 - t_k varies in the last bits),
    and to round-off (1e-10) to the same scheme on the harness's clock t_k = k h: that loop is
    the STOP-GAP for the harness's Jacobi mode (see the next test)."""
    rows = interop.run_libcosim(jacobi_plan)
    assert np.array_equal(rows[1:, 1:], interop.loop(jacobi_plan, "jacobi", clock="ns")[1:, 1:])
    assert interop.max_rel_diff(rows[1:], interop.loop(jacobi_plan, "jacobi")[1:]) < 1e-10
    # and it is a different scheme from the harness's Gauss-Seidel one
    gs, _ = interop.harness_rows(jacobi_plan)
    assert interop.max_rel_diff(rows[1:], gs[1:]) > 1e-3


def test_libcosim_executions_in_threads_at_once_equal_one_alone(jacobi_plan):
    """Three libcosim executions of the pair stepped from three threads at the same time (each
    step a ctypes call, which releases the GIL; libcosim's fixed-step algorithm steps the slaves
    on its own worker pool, whose size libcosimpy does not expose): each bitwise the run alone.
    The executions are set up before the threads: loading an FMU changes the process's working
    directory for a moment, in fmpy and in libcosim (set up from threads at once, the directory
    was once left in a folder libcosim had deleted), so interop.libcosim_execution is not for
    several threads at once."""
    from concurrent.futures import ThreadPoolExecutor
    cwd = os.getcwd()
    try:
        sv = interop.start_values(jacobi_plan)
        alone = interop.run_libcosim(jacobi_plan, sv)
        executions = [interop.libcosim_execution(jacobi_plan, sv) for _ in range(3)]
        with ThreadPoolExecutor(3) as pool:
            runs = list(pool.map(lambda ex: interop.libcosim_rows(ex, jacobi_plan.n_steps, jacobi_plan.h),
                                 executions))
        assert os.getcwd() == cwd
    finally:
        os.chdir(cwd)   # a failure here must not leave the next tests in another directory
    assert all(np.array_equal(r, alone, equal_nan=True) for r in runs)   # row 0: NaN (not observed)
    assert np.isfinite(alone[1:]).all()


def test_libcosim_matches_the_harness_jacobi_mode(jacobi_plan):
    rows = interop.run_libcosim(jacobi_plan)
    harness_jacobi, src = interop.harness_rows(jacobi_plan, "jacobi")
    # q, q_dot, I_P (the master records u_P as computed at t_k, not as applied)
    assert interop.max_rel_diff(rows[1:, :7], harness_jacobi[1:, :7]) < 1e-10


def test_jacobi_halves_the_stable_step(work):
    """The extra step of delay: the current loop's limit is (L/R) ln(gamma_I/(gamma_I - R)),
    about half of h_lim. At 0.75 h_lim the harness's Gauss-Seidel loop is stable and the
    Jacobi loop (what libcosim does) diverges; at 0.4 h_lim both are stable."""
    base = interop.constant_reference_scenario(T=0.02)
    plan = interop.make_plan(base, out_dir=work)
    L = [plan_param(plan, "L[1]"), plan_param(plan, "L[2]")]
    R = [plan_param(plan, "R[1]"), plan_param(plan, "R[2]")]
    hj = limits.h_limit_jacobi(L, R, plan.gamma_I)
    assert 0.45 < hj / plan.h_lim < 0.55
    for frac, jacobi_stable in ((0.75, False), (0.4, True)):
        n = 200
        h = frac * plan.h_lim
        p = interop.make_plan(interop.constant_reference_scenario(T=n * h, h=h), out_dir=work)
        gs = interop.loop(p, "gauss-seidel")
        I0 = np.max(np.abs(gs[:20, 5:7]))
        assert np.max(np.abs(gs[-20:, 5:7])) < I0, frac
        try:
            jac = interop.loop(p, "jacobi")
        except Exception as exc:  # noqa: BLE001 (the plant refuses a step once the current runs away)
            assert "fmi2DoStep" in str(exc)
            grows, detail = True, str(exc)
        else:
            detail = np.max(np.abs(jac[-20:, 5:7]))
            grows = not np.all(np.isfinite(jac)) or detail > 10 * I0
        assert grows != jacobi_stable, (frac, detail, I0)


def plan_param(plan: CasePlan, name: str) -> float:
    cp = pair.initialise(plan, "_pp")
    try:
        return cp.plant_parameters[name]
    finally:
        cp.free()


# -------------------------------------------------------------------------------------------- SSP

@pytest.fixture(scope="module")
def ssp_case(work):
    """A scenario file with a constant reference, beta = 4 (not the FMU's default 2), and an
    SSP archive of it written by the CLI."""
    scen = work / "const.json"
    scen.write_text('{"name": "const", "T": 0.005, "betas": [2, 4], '
                    '"cases": [{"name": "caption", "q_tilde0_deg": [5, -5]}], '
                    '"trajectory": {"type": "exponential", "q_d0_deg": [60, -45], "q_f_deg": [60, -45], "a": 2.0}, '
                    '"step": {"h": 5e-7}}')
    out = work / "system.ssp"
    assert cli.main(["ssp", str(scen), "--beta", "4", "-o", str(out)]) == 0
    plan = ssp.plan_for(scen, None, 4.0, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER, work)
    return scen, out, plan


def test_ssp_archive_holds_the_system(ssp_case):
    _, out, plan = ssp_case
    with zipfile.ZipFile(out) as z:
        names = set(z.namelist())
        assert {"SystemStructure.ssd", "resources/rled_plant.fmu", "resources/oya_controller.fmu",
                "resources/plant.ssv", "resources/controller.ssv"} <= names
        assert z.read("resources/rled_plant.fmu") == paths.DEFAULT_PLANT.read_bytes()
        root = ET.fromstring(z.read("SystemStructure.ssd"))
        ssv = {n: ET.fromstring(z.read(f"resources/{n}.ssv")) for n in ("plant", "controller")}
    assert root.tag == f"{SSD}SystemStructureDescription" and root.get("version") == "1.0"
    comps = {c.get("name"): c for c in root.iter(f"{SSD}Component")}
    assert set(comps) == {"plant", "controller"}
    assert comps["plant"].get("source") == "resources/rled_plant.fmu"
    conns = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
             for c in root.iter(f"{SSD}Connection")}
    assert conns == set(pair.CONNECTIONS)
    for name, comp in comps.items():   # every connected variable is a declared connector
        decl = {c.get("name"): c.get("kind") for c in comp.iter(f"{SSD}Connector")}
        for a, va, b, vb in pair.CONNECTIONS:
            if a == name:
                assert decl[va] == "output"
            if b == name:
                assert decl[vb] == "input"
    vals = {n: {p.get("name"): float(p.find(f"{SSV}Real").get("value")) for p in s.iter(f"{SSV}Parameter")}
            for n, s in ssv.items()}
    sv = interop.start_values(plan)
    assert vals["plant"] == sv.plant and vals["controller"] == sv.controller
    assert vals["controller"]["beta"] == 4.0 and vals["controller"]["u_bar[2]"] == case_run.simulate(plan).summary["u_bar"][1]
    exp = root.find(f"{SSD}DefaultExperiment")
    assert float(exp.get("stopTime")) == 0.005


def test_ssp_run_by_libcosim_matches_the_jacobi_run(ssp_case):
    """libcosim's from_ssp_file on the archive: bitwise the Jacobi scheme on libcosim's clock,
    and the same scheme on the harness's clock to round-off (beta = 4, h = 0.5 us = 0.13 h_lim, 10,000 steps)."""
    _, out, plan = ssp_case
    assert plan.beta == 4.0 and plan.n_steps == 10000
    rows = interop.run_libcosim_ssp(out, plan)
    assert np.array_equal(rows[1:, 1:], interop.loop(plan, "jacobi", clock="ns")[1:, 1:])
    # the harness's clock: round-off (the loop is the stop-gap for the master's Jacobi mode)
    assert interop.max_rel_diff(rows[1:], interop.loop(plan, "jacobi")[1:]) < 1e-10
    # the parameters did arrive: q(t_1) is next to the case's q0, not the FMU's default q0
    assert np.max(np.abs(rows[1, 1:3] - plan.q0)) < 1e-6


def test_ssp_default_step_is_a_quarter_of_h_lim(work):
    scen = work / "const_default_h.json"
    scen.write_text('{"T": 0.01, "betas": [2], "cases": [{"name": "zero", "q_tilde0_deg": [0, 0]}], '
                    '"trajectory": {"q_d0_deg": [10, 20], "q_f_deg": [10, 20]}}')
    out = work / "default_h.ssp"
    assert cli.main(["ssp", str(scen), "-o", str(out)]) == 0
    with zipfile.ZipFile(out) as z:
        root = ET.fromstring(z.read("SystemStructure.ssd"))
    step = float(next(e for e in root.iter() if e.tag.endswith("FixedStepAlgorithm")).get("baseStepSize"))
    plan = ssp.plan_for(scen, None, None, paths.DEFAULT_PLANT, paths.DEFAULT_CONTROLLER, work)
    assert step == math.floor(0.25 * plan.h_lim * 1e9) / 1e9
    assert step * 1e9 == round(step * 1e9)


def test_ssp_refusals_exit_2_one_line(work, ssp_case, capsys):
    def run(*argv):
        rc = cli.main(list(argv))
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        return rc, err[0]
    rc, line = run("ssp", str(paths.ROOT / "harness" / "scenarios" / "paper.json"), "-o", str(work / "p.ssp"))
    assert rc == 2 and "not constant" in line and not (work / "p.ssp").exists()
    scen = ssp_case[0]
    rc, line = run("ssp", str(scen), "--case", "nope", "-o", str(work / "x.ssp"))
    assert rc == 2 and "no case 'nope'" in line
    rc, line = run("ssp", str(scen), "--plant", str(paths.DEFAULT_CONTROLLER), "-o", str(work / "x.ssp"))
    assert rc == 2 and "swapped" in line
    rc, line = run("ssp", str(scen), "-o", str(work / "no" / "such" / "x.ssp"))
    assert rc == 2 and "cannot write the SSP archive" in line


def test_ssp_archive_validates_against_the_ssp_1_0_schemas(ssp_case):
    """fmpy's SSP reader (an independent parser) with validation against the SSP 1.0 XSDs it
    ships: the .ssd and both bound .ssv files are valid and carry the same values."""
    from fmpy.ssp.ssd import read_ssd
    _, out, plan = ssp_case
    ssd = read_ssd(str(out), validate=True)
    assert [e.name for e in ssd.system.elements] == ["plant", "controller"]
    assert len(ssd.system.connections) == 6
    sv = interop.start_values(plan)
    for e, want in zip(ssd.system.elements, (sv.plant, sv.controller)):
        (pb,) = e.parameterBindings
        got = {p.name: float(p.value) for ps in pb.parameterValues for p in ps.parameters}
        assert got == want


def test_ssp_carries_both_masters_annotations_with_the_same_step(ssp_case):
    """OMSimulator builds the system only with its own annotation on the System (org.openmodelica:
    oms:SimulationInformation/oms:FixedStepMaster with the step); libcosim reads OSP's on the
    DefaultExperiment. Both are there, with the archive's one step, where each master looks."""
    _, out, plan = ssp_case
    with zipfile.ZipFile(out) as z:
        root = ET.fromstring(z.read("SystemStructure.ssd"))
    ssc = "{http://ssp-standard.org/SSP1/SystemStructureCommon}"
    oms = "{https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd}"
    osp = "{http://opensimulationplatform.com/SSP/OSPAnnotations}"
    system = root.find(f"{SSD}System")
    annotations = system.findall(f"{SSD}Annotations/{ssc}Annotation")
    assert [a.get("type") for a in annotations] == ["org.openmodelica"]
    (master,) = annotations[0].findall(f"{oms}Annotations/{oms}SimulationInformation/{oms}FixedStepMaster")
    assert master.get("description") == "oms-ma"
    (osp_step,) = root.findall(f"{SSD}DefaultExperiment/{SSD}Annotations/{ssc}Annotation/{osp}Algorithm/"
                               f"{osp}FixedStepAlgorithm")
    assert float(master.get("stepSize")) == float(osp_step.get("baseStepSize")) == ssp.ssp_step(plan) == 5e-7
    # the System's annotations come last in it, where SSP 1.0's TSystem has them
    assert list(system)[-1].tag == f"{SSD}Annotations"
    assert len(root.findall(f".//{oms}FixedStepMaster")) == 1
