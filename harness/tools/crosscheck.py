"""The FMUs' results in the layout of the FMI Cross-Check (github.com/modelica/fmi-cross-check):

    python -m harness crosscheck -o DIR [--fmi 2|3] [--plant P] [--controller C]

writes, for each of the two FMUs of the chosen version, the folder

    DIR/fmus/<2.0|3.0>/cs/<platform>/rled-fmu/<version>/<id>/
        <id>.fmu         the FMU, byte for byte
        <id>_in.csv      the inputs (time first, names quoted as in the model description, linear
                         between rows)
        <id>_ref.csv     the reference result (time first, at most 10 outputs)
        <id>_ref.opt     StartTime, StopTime, StepSize, RelTol
        ReadMe.md        how the result was made, and the closed loop the FMU belongs to

<platform> is this machine's (FMI 2.0: linux64, win64, darwin64; FMI 3.0: the platform tuple,
e.g. x86_64-linux), <version> the FMU's model version. The experiment is the one the FMU itself
carries (the layered standard fmi-ls-ref, fmu_src/tools/reference_results.py): its
DefaultExperiment, its input table and its outputs. The reference result here is computed again by
this harness's own fixed-step master (harness.system.fmu: the inputs interpolated at each
communication point and set before each step, the outputs read after it), not copied from the
FMU, so the folder compares two masters. The layout is per FMU; the closed loop of the pair is a
note in each ReadMe (and `harness ssp` exports it as one system).
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import platform
import shutil
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from harness.system import errors, paths, pair
from harness.system import fmu as fmu_mod

EXTRA = "extra/org.fmi-standard.fmi-ls-ref/"
TOOL = "rled-fmu"
REL_TOL = 1e-6   # _ref.opt's RelTol: the FMUs integrate with fixed steps inside, it guides a comparison only


class CrossCheckError(errors.InputError):
    """The FMU cannot be exported in the cross-check layout (exit 2)."""


def platform_folder(fmi: int) -> str:
    machine = platform.machine().lower().replace("amd64", "x86_64").replace("arm64", "aarch64")
    system = {"Linux": "linux", "Windows": "windows", "Darwin": "darwin"}.get(platform.system(), platform.system())
    if fmi == 2:
        legacy = {("x86_64", "linux"): "linux64", ("x86_64", "windows"): "win64", ("x86_64", "darwin"): "darwin64"}
        return legacy.get((machine, system), f"{machine}-{system}")
    return f"{machine}-{system}"


def read_table(text: str) -> tuple[list[str], np.ndarray]:
    rows = list(csv.reader(io.StringIO(text)))
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:]], dtype=float)


def packaged_experiment(path: Path, ident: str) -> tuple[list[str], np.ndarray, list[str]]:
    """(input names, input table with time first, output names) of the FMU's fmi-ls-ref experiment."""
    try:
        with zipfile.ZipFile(path) as z:
            inputs = z.read(f"{EXTRA}{ident}_in.csv").decode()
            ref = z.read(f"{EXTRA}{ident}_ref.csv").decode()
    except KeyError:
        raise CrossCheckError(f"{path}: the FMU carries no reference experiment ({EXTRA}{ident}_in.csv, "
                              f"_ref.csv; ./build.sh packs them)") from None
    in_names, table = read_table(inputs)
    out_names = next(csv.reader(io.StringIO(ref)))
    return in_names[1:], table, out_names[1:]


def grid(stop: float, step: float, variable_step: bool) -> list[float]:
    """The communication points after 0: k step while below the stop time, then the stop time
    itself when the step does not divide it and the FMU can take a shorter last step (FMPy's
    simulate_fmu takes the same points)."""
    points: list[float] = []
    t, k = 0.0, 0
    while not (t > stop or math.isclose(t, stop)):
        nxt = (k + 1) * step
        if nxt > stop and not math.isclose(nxt, stop):
            if not variable_step:
                break
            nxt = stop
        points.append(nxt)
        t, k = nxt, k + 1
    return points


def simulate(path: Path, in_names: list[str], table: np.ndarray, out_names: list[str], stop: float,
             step: float) -> np.ndarray:
    """Rows (time, outputs...) of the fixed-step experiment, at 0 and every point of grid()."""
    f = fmu_mod.load(path, "crosscheck")
    try:
        points = grid(stop, step, bool(f.model_description.coSimulation.canHandleVariableCommunicationStepSize))
        in_vrs, out_vrs = f.vrs(in_names), f.vrs(out_names)

        def inputs_at(t: float) -> list[float]:
            return [float(np.interp(t, table[:, 0], table[:, j + 1])) for j in range(len(in_names))]

        f.setup_experiment(0.0, stop)
        f.enter_initialization_mode()
        f.set_real(in_vrs, inputs_at(0.0))
        f.exit_initialization_mode()
        rows = [[0.0, *f.get_real(out_vrs)]]
        t = 0.0
        for t_next in points:
            f.set_real(in_vrs, inputs_at(t))
            f.do_step(t, t_next - t)
            t = t_next
            rows.append([t, *f.get_real(out_vrs)])
        f.terminate()
    except fmu_mod.FMICallException as exc:
        raise errors.RunError(f"{path}: the reference experiment failed ({exc}; {'; '.join(f.messages())})") from None
    finally:
        f.free()
    return np.array(rows)


def csv_text(names: list[str], rows: np.ndarray) -> str:
    lines = [",".join(['"time"', *(f'"{n}"' for n in names)])]
    lines += [",".join(repr(float(x)) for x in r) for r in rows]
    return "\n".join(lines) + "\n"


def opt_text(stop: float, step: float) -> str:
    return f"StartTime, 0.0\nStopTime, {stop!r}\nStepSize, {step!r}\nRelTol, {REL_TOL!r}\n"


def readme(md: Any, ident: str, kind: str, in_names: list[str], out_names: list[str], stop: float, step: float,
           other: str) -> str:
    conns = [(a, va, b, vb) for a, va, b, vb in pair.CONNECTIONS if kind in (a, b)]
    loop = "\n".join(f"- {a}.{va} -> {b}.{vb}" for a, va, b, vb in conns)
    return (f"# {ident} ({md.modelName}), FMI {md.fmiVersion} co-simulation\n\n"
            f"{md.description}\n\n"
            f"Exported by {TOOL} {md.version} ({md.generationTool}).\n\n"
            f"## The reference result\n\n"
            f"- Experiment: the FMU's DefaultExperiment, 0 to {stop!r} s with the fixed communication step "
            f"{step!r} s (a last, shorter step ends at the stop time where the step does not divide it; "
            f"`{ident}_ref.opt`); every parameter at its start value.\n"
            f"- Inputs: {', '.join(in_names)} from `{ident}_in.csv`, linear between its rows, set before each "
            f"step; any other input keeps its start value.\n"
            f"- Outputs in `{ident}_ref.csv`: {', '.join(out_names)}, read after each step (the first row after "
            f"the initialisation).\n"
            f"- Computed by the {TOOL} harness's fixed-step master (`python -m harness crosscheck`); the FMU "
            f"carries the same experiment and FMPy's result of it "
            f"(`extra/org.fmi-standard.fmi-ls-ref/`, the layered standard fmi-ls-ref). Compare with "
            f"`fmpy.util.validate_signal`.\n\n"
            f"## The closed loop\n\n"
            f"The layout is per FMU; this one is half of a closed loop with {other}:\n\n{loop}\n\n"
            f"with the reference trajectory q_d, q_d_dot on the controller's inputs. The loop's results and "
            f"the paper's checks: `rled-harness paper` (results/paper/report.md); the loop as one SSP "
            f"system: `rled-harness ssp`.\n")


def export(path: Path, kind: str, other: str, out: Path) -> Path:
    md = fmu_mod.model_description(path)
    ident = md.coSimulation.modelIdentifier
    fmi = 3 if md.fmiVersion.startswith("3") else 2
    exp = md.defaultExperiment
    if exp is None or exp.stopTime is None or exp.stepSize is None:
        raise CrossCheckError(f"{path}: the FMU has no DefaultExperiment with stopTime and stepSize")
    stop, step = float(exp.stopTime), float(exp.stepSize)
    in_names, table, out_names = packaged_experiment(path, ident)
    rows = simulate(path, in_names, table, out_names, stop, step)
    stop = float(rows[-1, 0])   # the last communication point (the stop time, or the last whole step)
    folder = out / "fmus" / f"{fmi}.0" / "cs" / platform_folder(fmi) / TOOL / str(md.version) / ident
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, folder / f"{ident}.fmu")
    (folder / f"{ident}_in.csv").write_text(csv_text(in_names, table))
    (folder / f"{ident}_ref.csv").write_text(csv_text(out_names, rows))
    (folder / f"{ident}_ref.opt").write_text(opt_text(stop, step))
    (folder / "ReadMe.md").write_text(readme(md, ident, kind, in_names, out_names, stop, step, other))
    return folder


def add_parser(sub: Any, debug_default: Any) -> None:
    """The ``crosscheck`` subcommand (called by harness/cli.py)."""
    sp = sub.add_parser("crosscheck", help="both FMUs' results in the FMI Cross-Check layout (harness/tools/crosscheck.py)",
                        description=__doc__.split("\n\n")[0] + " See harness/tools/crosscheck.py.")
    sp.add_argument("-o", "--out", metavar="DIR", required=True, help="the folder that gets fmus/...")
    paths.add_fmu_arguments(sp)
    sp.add_argument("--debug", action="store_true", default=debug_default, help=argparse.SUPPRESS)


def cli_main(args: Any) -> int:
    """``python -m harness crosscheck``: one folder per FMU; 0, or InputError (exit 2)."""
    pair.check_fmus(args.plant, args.controller)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CrossCheckError(f"{out}: cannot write ({exc.strerror or exc})") from None
    for kind, path, other in (("plant", args.plant, "the controller"), ("controller", args.controller, "the plant")):
        folder = export(Path(path), kind, other, out)
        print(f"{folder}: {kind}")
    return 0
