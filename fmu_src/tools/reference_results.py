"""Reference results inside each FMU, as the layered standard fmi-ls-ref ships them:

    extra/org.fmi-standard.fmi-ls-ref/fmi-ls-manifest.xml   the manifest (role "testcase": the inputs,
                                                           role "result": the outputs)
    extra/org.fmi-standard.fmi-ls-ref/<id>_in.csv          the experiment's inputs, time first
    extra/org.fmi-standard.fmi-ls-ref/<id>_ref.csv         its outputs, time first
    documentation/fmi-ls-ref.txt                           the experiment in words

The experiment is the FMU's DefaultExperiment (start 0, stopTime, stepSize of its
modelDescription.xml, from modelDescription/<spec>.toml; the step is the communication step), every parameter at its start value, and
the inputs of <id>_in.csv, linear between its rows (what FMPy's simulate_fmu does with an input
table). The plant's voltages are its holding voltage u_hold (read from the FMU after its
initialisation) plus up to 1.5 V of piecewise-linear excitation; the controller sees joint angles
that leave their start values by up to 2 mrad and come back, zero currents, and a constant
reference at the joint angles' start values (an open loop: its voltages are the controller's
demand with no motor to answer it, far beyond any motor's range). The outputs are
those of FMPy's co-simulation of the x86_64-linux binary just built, written with repr (the
shortest text that reads back as the same double), so the same sources give the same bytes on
every build, and the one file serves the binaries of every platform (which are compiled with
-ffp-contract=off and agree with it within the tolerance of fmpy.util.validate_signal).

build_fmus.build_one calls ``package`` once per FMU it builds, on the unzipped FMU folder, before
zipping (this file is part of the build's fingerprint: a change here rebuilds the FMUs).
A sanitizer build (its binary cannot be loaded into this process) gets no reference result.
"""
from __future__ import annotations

import contextlib
import io
import math
from pathlib import Path
from typing import Any

EXTRA = "extra/org.fmi-standard.fmi-ls-ref"
LS_VERSION = "1.0.0-alpha.1"
LS_DESCRIPTION = "Layered Standard providing information on related files included in an FMU."

# the outputs recorded (at most 10, as the FMI Cross-Check rules allow), by spec
OUTPUTS = {
    "plant": ["q[1]", "q[2]", "q_dot[1]", "q_dot[2]", "I_P[1]", "I_P[2]"],
    "controller": ["u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]", "int_s_hat[1]", "int_s_hat[2]"],
}
# fractions of the stop time at which the piecewise-linear inputs have their corners
CORNERS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
PLANT_EXCITATION_V = ((0.0, 0.0), (1.5, -1.0), (1.5, 1.0), (-1.0, 1.0), (-1.0, -0.5), (0.0, 0.0))
CONTROLLER_Q_OFFSET_RAD = ((0.0, 0.0), (1e-3, -5e-4), (2e-3, 0.0), (1e-3, 5e-4), (0.0, 0.0), (0.0, 0.0))


def experiment(md: Any) -> tuple[float, float]:
    """(stop time, step size) of the DefaultExperiment."""
    return float(md.defaultExperiment.stopTime), float(md.defaultExperiment.stepSize)


def _start(md: Any, name: str) -> float:
    for v in md.modelVariables:
        if v.name == name:
            return float(v.start or 0.0)
    raise KeyError(name)


def _read_outputs_at_start(fmu_dir: Path, names: list[str]) -> dict[str, float]:
    from fmpy import simulate_fmu
    res = simulate_fmu(str(fmu_dir), stop_time=0.0, output=names, output_interval=1.0)
    return {n: float(res[n][0]) for n in names}


def inputs(spec_name: str, md: Any, fmu_dir: Path) -> tuple[list[str], list[tuple[float, ...]]]:
    """(input names, rows of (time, values...)) of the reference experiment."""
    stop, _ = experiment(md)
    times = [round(c * stop, 12) for c in CORNERS]
    if spec_name == "plant":
        hold = _read_outputs_at_start(fmu_dir, ["u_hold[1]", "u_hold[2]"])
        names = ["u_P[1]", "u_P[2]"]
        rows = [(t, hold["u_hold[1]"] + e1, hold["u_hold[2]"] + e2) for t, (e1, e2) in zip(times, PLANT_EXCITATION_V)]
        return names, rows
    names = ["q[1]", "q[2]", "I_P[1]", "I_P[2]", "q_d[1]", "q_d[2]", "q_d_dot[1]", "q_d_dot[2]"]
    q0 = (_start(md, "q[1]"), _start(md, "q[2]"))
    rows = []
    for t, (d1, d2) in zip(times, CONTROLLER_Q_OFFSET_RAD):
        rows.append((t, q0[0] + d1, q0[1] + d2, 0.0, 0.0, q0[0], q0[1], 0.0, 0.0))
    return names, rows


def csv_text(names: list[str], rows: list[tuple[float, ...]]) -> str:
    """Time first, the variables' names quoted as in the model description, values with repr."""
    lines = [",".join(['"time"', *(f'"{n}"' for n in names)])]
    for r in rows:
        if not all(math.isfinite(x) for x in r):
            raise SystemExit(f"build failed: the reference result has a non-finite value at t = {r[0]!r}")
        lines.append(",".join(repr(float(x)) for x in r))
    return "\n".join(lines) + "\n"


def simulate(fmu_dir: Path, spec_name: str, md: Any, names: list[str],
             rows: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
    """The outputs of FMPy's co-simulation of the experiment."""
    import numpy as np
    from fmpy import simulate_fmu
    stop, step = experiment(md)
    signals = np.array(rows, dtype=[("time", np.float64)] + [(n, np.float64) for n in names])
    with contextlib.redirect_stdout(io.StringIO()):  # fmpy prints a line per input left at its start value
        res = simulate_fmu(str(fmu_dir), start_time=0.0, stop_time=stop, output_interval=step, input=signals,
                           output=OUTPUTS[spec_name])
    return [tuple(float(row[k]) for k in ("time", *OUTPUTS[spec_name])) for row in res]


def manifest(ident: str) -> str:
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<fmiReferences\n'
            f'    xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest"\n'
            f'    fmi-ls:fmi-ls-name="org.fmi-standard.fmi-ls-ref"\n'
            f'    fmi-ls:fmi-ls-version="{LS_VERSION}"\n'
            f'    fmi-ls:fmi-ls-description="{LS_DESCRIPTION}">\n'
            f'    <Related type="text/csv" source="{ident}_in.csv" role="testcase" '
            f'description="Inputs of the default experiment, linear between rows"/>\n'
            f'    <Related type="text/csv" source="{ident}_ref.csv" role="result" '
            f'description="Outputs of the default experiment with the inputs of {ident}_in.csv"/>\n'
            f'    <Related type="text/plain" source="../../documentation/fmi-ls-ref.txt" role="document" '
            f'description="The reference experiment and how to compare with it"/>\n'
            f'</fmiReferences>\n')


def documentation(ident: str, md: Any, names: list[str], outputs: list[str]) -> str:
    stop, step = experiment(md)
    return (f"Reference result of {ident} (layered standard fmi-ls-ref, extra/org.fmi-standard.fmi-ls-ref/)\n\n"
            f"Experiment: the DefaultExperiment of modelDescription.xml, start time 0, stop time {stop!r} s,\n"
            f"communication step {step!r} s; every parameter at its start value; the inputs\n"
            f"{', '.join(names)} from {ident}_in.csv, linear between its rows, set before each step\n"
            f"(FMPy's simulate_fmu with input=...). Other inputs keep their start values.\n\n"
            f"Result: {ident}_ref.csv, time first, then {', '.join(outputs)} at every communication\n"
            f"point, computed with FMPy's co-simulation of the x86_64-linux binary of this FMU. The\n"
            f"binaries of the other platforms agree with it within the band of fmpy.util.validate_signal.\n\n"
            f"Compare: simulate with the same inputs and step, then, per output, validate_signal(t, y, t_ref,\n"
            f"y_ref) must find no sample outside the band.\n")


def package(spec_name: str, fmu_dir: Path, cflags: list[str]) -> None:
    """Write the reference experiment into the unzipped FMU folder fmu_dir, whose model
    description and native binary are in place (see the module doc)."""
    if any(f.startswith("-fsanitize") for f in cflags):
        return
    from fmpy import read_model_description
    md = read_model_description(str(fmu_dir), validate=False)
    ident = md.coSimulation.modelIdentifier
    names, rows = inputs(spec_name, md, fmu_dir)
    extra = fmu_dir / EXTRA
    extra.mkdir(parents=True, exist_ok=True)
    (extra / f"{ident}_in.csv").write_text(csv_text(names, rows))
    (extra / f"{ident}_ref.csv").write_text(csv_text(OUTPUTS[spec_name], simulate(fmu_dir, spec_name, md, names, rows)))
    (extra / "fmi-ls-manifest.xml").write_text(manifest(ident))
    docs = fmu_dir / "documentation"
    docs.mkdir(exist_ok=True)
    (docs / "fmi-ls-ref.txt").write_text(documentation(ident, md, names, OUTPUTS[spec_name]))
