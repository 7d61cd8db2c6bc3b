"""Export the connected plant + controller as an SSP 1.0 archive (System Structure and
Parameterization), for masters that read SSP (libcosim's ``from_ssp_file``, OMSimulator, ...).

    python -m harness ssp <scenario> [--case NAME] [--beta B] [--plant P] [--controller C] -o system.ssp

The archive (a zip)::

    SystemStructure.ssd          the system: two components, their connectors, six connections,
                                 a DefaultExperiment (0 .. T); the fixed step twice, in each
                                 master's own annotation: OSP's FixedStepAlgorithm on the
                                 DefaultExperiment (libcosim reads it when no step is given) and
                                 OpenModelica's FixedStepMaster on the System (OMSimulator needs
                                 it to build the system at all)
    resources/rled_plant.fmu     both FMUs, byte for byte those given
    resources/oya_controller.fmu
    resources/plant.ssv          parameter values (SSP 1.0 ParameterValues), bound to the
    resources/controller.ssv     components with ssd:ParameterBinding source="resources/..."

The parameter values are exactly those the harness sets for the chosen case: the plant's
scenario overrides and q0; the controller's overrides, beta, and u_bar = the plant's u_hold
(read from the plant after its initialisation, as the harness does). SSP has no signal source
for the reference, so the reference is held constant: the controller's inputs q_d, q_d_dot get
the start values q_d(0), 0. That is the harness's run only when the scenario's reference is
constant (an exponential trajectory with q_f_deg = q_d0_deg); for any other trajectory the export
is refused unless ``--hold-reference`` (then the SSP holds q_d(0), a different experiment).

Step size. SSP masters that step every FMU with the outputs of the previous step (libcosim's
fixed-step algorithm: a Jacobi scheme, see harness/tools/interop.py) delay the controller's output by
one step, which about halves the stable step (the Jacobi limit ~ L/gamma_I against the harness's
h_lim ~ 2 L/gamma_I). Unless the scenario fixes step.h, the archive's step is therefore
0.25 h_lim (rounded down to whole nanoseconds, libcosim's time unit), not the harness's 0.5 h_lim.

FMI 3.0 FMUs (--fmi 3) are embedded the same way, their Float64 connectors as ssc:Real; SSP 1.0
itself describes FMI 1.0 and 2.0 components, so a master reading SSP 1.0 may refuse them.
"""
from __future__ import annotations

import argparse
import io
import math
import zipfile
from pathlib import Path

from harness.tools import interop
from harness.system.plan import CasePlan
from harness.coupling import base
from harness.system import errors
from harness.system import pair
from harness.system import paths
from harness.system.fmu import REAL_TYPES
from harness.execution import planning

NS_SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
NS_SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
NS_SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
NS_OSP = "http://opensimulationplatform.com/SSP/OSPAnnotations"
NS_OMS = "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"
FMU_MIME = "application/x-fmu-sharedlibrary"
SSP_H_FRACTION = 0.25


def quoteattr(text: str) -> str:
    """xml.sax.saxutils.quoteattr, imported here: it pulls in urllib.request and http.client,
    a third of the command-line parser's start-up."""
    from xml.sax.saxutils import quoteattr as quote
    return quote(text)


class SspError(errors.InputError):
    """The scenario cannot be exported as asked (exit 2)."""


def ssp_step(plan: CasePlan) -> float:
    """The archive's fixed step: step.h of the scenario, else 0.25 h_lim in whole nanoseconds."""
    if plan.h_requested is not None:
        return plan.h
    if not math.isfinite(plan.h_lim):
        return base.DEFAULT_H_NO_LIMIT
    return math.floor(SSP_H_FRACTION * plan.h_lim * 1e9) / 1e9


def _real(v: float) -> str:
    return repr(float(v))


def _ssv(name: str, values: dict[str, float]) -> str:
    params = "\n".join(f'    <ssv:Parameter name={quoteattr(k)}><ssv:Real value="{_real(v)}"/></ssv:Parameter>'
                       for k, v in values.items())
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<ssv:ParameterSet xmlns:ssv="{NS_SSV}" version="1.0" name={quoteattr(name)}>\n'
            f'  <ssv:Parameters>\n{params}\n  </ssv:Parameters>\n</ssv:ParameterSet>\n')


def _connectors(fmu_path: str, used: set[str]) -> str:
    """ssd:Connectors of a component: every Real (FMI 3.0: Float64) input, output and parameter that
    is connected or bound, with the causality of the FMU's modelDescription."""
    from fmpy import read_model_description
    md = read_model_description(fmu_path, validate=False)
    kinds = {"input": "input", "output": "output", "parameter": "parameter",
             "calculatedParameter": "calculatedParameter"}
    out = []
    for v in md.modelVariables:
        if v.name in used and v.type in REAL_TYPES and v.causality in kinds:
            out.append(f'        <ssd:Connector name={quoteattr(v.name)} kind="{kinds[v.causality]}"><ssc:Real/>'
                       f'</ssd:Connector>')
    return "\n".join(out)


def system_structure(plan: CasePlan, sv: interop.StartValues, h: float,
                     plant_src: str, controller_src: str) -> str:
    """The SystemStructure.ssd text."""
    comps = []
    for name, fmu_path, src, values in (("plant", plan.plant_path, plant_src, sv.plant),
                                        ("controller", plan.controller_path, controller_src, sv.controller)):
        used = set(values) | {va for a, va, b, vb in interop.CONNECTIONS if a == name} \
            | {vb for a, va, b, vb in interop.CONNECTIONS if b == name}
        comps.append(
            f'      <ssd:Component name="{name}" type="{FMU_MIME}" source={quoteattr(src)}>\n'
            f'        <ssd:Connectors>\n{_connectors(fmu_path, used)}\n        </ssd:Connectors>\n'
            f'        <ssd:ParameterBindings>\n'
            f'          <ssd:ParameterBinding type="application/x-ssp-parameter-set" '
            f'source="resources/{name}.ssv"/>\n'
            f'        </ssd:ParameterBindings>\n'
            f'      </ssd:Component>')
    conns = "\n".join(f'      <ssd:Connection startElement="{a}" startConnector={quoteattr(va)} '
                      f'endElement="{b}" endConnector={quoteattr(vb)}/>' for a, va, b, vb in interop.CONNECTIONS)
    nl = "\n"
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<ssd:SystemStructureDescription xmlns:ssd="{NS_SSD}" xmlns:ssc="{NS_SSC}" xmlns:ssv="{NS_SSV}" '
            f'xmlns:osp="{NS_OSP}" xmlns:oms="{NS_OMS}" version="1.0" name="rled_oya" generationTool="rled-fmu harness/tools/ssp.py">\n'
            f'  <ssd:System name="rled_oya" description={quoteattr(f"case {plan.name}: RLED arm under the Oya-Su-Kobayashi controller, constant reference")}>\n'
            f'    <ssd:Elements>\n{nl.join(comps)}\n    </ssd:Elements>\n'
            f'    <ssd:Connections>\n{conns}\n    </ssd:Connections>\n'
            f'    <ssd:Annotations>\n'
            f'      <ssc:Annotation type="org.openmodelica">\n'
            f'        <oms:Annotations>\n'
            f'          <oms:SimulationInformation>\n'
            f'            <oms:FixedStepMaster description="oms-ma" stepSize="{_real(h)}"/>\n'
            f'          </oms:SimulationInformation>\n'
            f'        </oms:Annotations>\n'
            f'      </ssc:Annotation>\n'
            f'    </ssd:Annotations>\n'
            f'  </ssd:System>\n'
            f'  <ssd:DefaultExperiment startTime="0.0" stopTime="{_real(plan.T)}">\n'
            f'    <ssd:Annotations>\n'
            f'      <ssc:Annotation type="com.opensimulationplatform">\n'
            f'        <osp:Algorithm><osp:FixedStepAlgorithm baseStepSize="{_real(h)}"/></osp:Algorithm>\n'
            f'      </ssc:Annotation>\n'
            f'    </ssd:Annotations>\n'
            f'  </ssd:DefaultExperiment>\n'
            f'</ssd:SystemStructureDescription>\n')


def _is_constant(plan: CasePlan) -> bool:
    import numpy as np
    traj = plan.make_trajectory()
    ts = np.linspace(0.0, plan.T, 101)
    qd, qdd = traj.evaluate(ts)
    return bool(np.all(qd == qd[0]) and not np.any(qdd))


def export(plan: CasePlan, out: str | Path, hold_reference: bool = False) -> tuple[Path, float]:
    """Write the SSP archive of one case plan; (path, the archive's step)."""
    out = Path(out)
    if not _is_constant(plan):
        if not hold_reference:
            raise SspError(f"{plan.name}: the scenario's reference is not constant, and SSP has no source for it: "
                           f"use a constant trajectory (q_f_deg = q_d0_deg) or --hold-reference to hold q_d(0)")
    sv = interop.start_values(plan, hold_reference=hold_reference)
    h = ssp_step(plan)
    ssd = system_structure(plan, sv, h, "resources/rled_plant.fmu", "resources/oya_controller.fmu")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("SystemStructure.ssd", ssd)
        z.write(plan.plant_path, "resources/rled_plant.fmu")
        z.write(plan.controller_path, "resources/oya_controller.fmu")
        z.writestr("resources/plant.ssv", _ssv("plant", sv.plant))
        z.writestr("resources/controller.ssv", _ssv("controller", sv.controller))
    from harness.output.results import atomic_write_bytes
    if not out.parent.is_dir():
        raise SspError(f"{out}: cannot write the SSP archive (no folder {out.parent})")
    try:
        atomic_write_bytes(out, buf.getvalue())
    except OSError as exc:
        raise SspError(f"{out}: cannot write the SSP archive ({exc.strerror or exc})") from None
    return out, h


def plan_for(scenario_path: str | Path, case: str | None, beta: float | None,
             plant: str | Path, controller: str | Path, out_dir: Path) -> CasePlan:
    """The case plan of (case, beta) of a scenario file (the first of each by default; any
    positive beta may be given)."""
    from harness.execution.scenario import load_scenario
    scen = load_scenario(scenario_path)
    names = [c["name"] for c in scen.cases]
    if case is not None and case not in names:
        raise SspError(f"{scenario_path}: --case: no case {case!r} (it has {', '.join(names)})")
    scen = scen.with_overrides(cases=[case or names[0]], betas=[beta if beta is not None else scen.betas[0]])
    plans = planning.make_plans(scen, out_dir, plant, controller)
    return plans[0]


def add_parser(sub, parser_class, debug_default) -> None:  # noqa: ANN001, ARG001 (argparse objects)
    """The ``ssp`` subcommand (called by harness/cli.py)."""
    sp = sub.add_parser("ssp", help="export one case as an SSP archive (SystemStructure.ssd + both FMUs)",
                        description=__doc__.split("\n\n")[0].replace("``", "") + " See harness/tools/ssp.py.")
    sp.add_argument("scenario", help="scenario file (.json or .toml); its reference must be constant")
    sp.add_argument("-o", "--out", metavar="FILE.ssp", required=True, help="the archive to write")
    sp.add_argument("--case", metavar="NAME", help="initial-error case (default: the first)")
    sp.add_argument("--beta", type=float, metavar="B", help="beta (default: the scenario's first)")
    paths.add_fmu_arguments(sp)
    sp.add_argument("--hold-reference", action="store_true",
                    help="export a non-constant reference held at q_d(0) (a different experiment)")
    sp.add_argument("--debug", action="store_true", default=debug_default, help=argparse.SUPPRESS)


def cli_main(args) -> int:  # noqa: ANN001
    """``python -m harness ssp``: write the archive, print what it holds; 0, or InputError (exit 2)."""
    import tempfile
    if args.beta is not None and not (math.isfinite(args.beta) and args.beta > 0):
        raise SspError(f"--beta: expected a positive finite number, got {args.beta!r}")
    pair.check_fmus(args.plant, args.controller)
    with tempfile.TemporaryDirectory() as tmp:
        plan = plan_for(args.scenario, args.case, args.beta, args.plant, args.controller, Path(tmp))
        path, h = export(plan, args.out, hold_reference=args.hold_reference)
    print(f"{path}: SSP 1.0 archive of case {plan.name} (beta = {plan.beta:g}), T = {plan.T:g} s, fixed step "
          f"{h:.6g} s = {h / plan.h_lim:.3g} h_lim (Jacobi masters need <= about 0.5 h_lim)")
    return 0
