"""`python -m harness crosscheck`: the FMI Cross-Check layout for both FMUs of both FMI versions,
checked against the repository's rules (FMI-CROSS-CHECK-RULES.md, sections 9.1.4, 9.1.5 and
Appendix B, as its validate_repo.py checks them: folders, file names and sizes, a valid model
description of the right version and type, a readable _ref.opt, CSVs whose first column is a
non-decreasing time and whose names are the FMU's variables), then simulated by FMPy's own
simulate_fmu with the folder's _in.csv and _ref.opt and compared with _ref.csv by
fmpy.util.validate_signal; a deliberately wrong _ref.csv fails both."""
from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.util import read_csv, read_ref_opt_file, validate_signal

from harness import cli
from harness.tools import crosscheck

MODELS = ("rled_plant", "oya_controller")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("xc")
    for fmi in ("2", "3"):
        assert cli.main(["crosscheck", "-o", str(out), "--fmi", fmi]) == 0
    return out


def model_dirs(out: Path) -> list[Path]:
    return sorted(p for p in (out / "fmus").glob("*/*/*/*/*/*") if p.is_dir())


def rule_problems(model_dir: Path, root: Path) -> list[str]:
    """The layout rules for one model folder (an empty list: compliant)."""
    problems = []
    parts = model_dir.relative_to(root).parts
    if len(parts) != 7 or parts[0] != "fmus":
        return [f"{model_dir}: not fmus/<version>/<type>/<platform>/<tool>/<tool version>/<model>"]
    _, version, kind, plat, tool, tool_version, model = parts
    if version not in ("2.0", "3.0") or kind != "cs":
        problems.append(f"{model_dir}: version {version}, type {kind}")
    if version == "2.0" and plat not in ("c-code", "darwin64", "linux32", "linux64", "win32", "win64"):
        problems.append(f"{model_dir}: platform {plat} is not one of FMI 2.0's")
    for f in model_dir.iterdir():
        limit = 10e6 if f.suffix == ".fmu" else 1e6
        if f.stat().st_size > limit:
            problems.append(f"{f}: larger than {limit:g} bytes")
    names = {f.name for f in model_dir.iterdir()}
    for need in (f"{model}.fmu", f"{model}_ref.csv", f"{model}_ref.opt"):
        if need not in names:
            problems.append(f"{model_dir}: no {need}")
    if problems:
        return problems
    try:
        md = read_model_description(str(model_dir / f"{model}.fmu"), validate=True)
    except Exception as exc:  # noqa: BLE001
        return [f"{model}.fmu: {exc}"]
    if md.fmiVersion != version or md.coSimulation is None:
        problems.append(f"{model}.fmu: FMI {md.fmiVersion}, coSimulation {md.coSimulation is not None}")
    try:
        opts = read_ref_opt_file(str(model_dir / f"{model}_ref.opt"))
    except Exception as exc:  # noqa: BLE001
        return problems + [f"{model}_ref.opt: {exc}"]
    variables = {v.name: v for v in md.modelVariables}
    for suffix, causality in (("_in.csv", "input"), ("_ref.csv", None)):
        p = model_dir / f"{model}{suffix}"
        if not p.is_file():
            continue
        with open(p, newline="") as f:
            header_line = f.readline().rstrip("\n")
        header = header_line.split(",")
        if header[0] != '"time"' or not all(h.startswith('"') and h.endswith('"') for h in header):
            problems.append(f"{p.name}: the first line is not quoted names starting with \"time\"")
        rows = list(csv.reader(open(p, newline="")))[1:]
        if any(cell.startswith('"') for r in rows for cell in r):
            problems.append(f"{p.name}: a quoted number")
        data = np.array([[float(x) for x in r] for r in rows])
        if data.shape[0] > 1 and np.any(np.diff(data[:, 0]) < 0):
            problems.append(f"{p.name}: time is not monotonically increasing")
        for h in header[1:]:
            name = h.strip('"')
            if name not in variables:
                problems.append(f"{p.name}: variable {name!r} does not exist in the FMU")
            elif causality and variables[name].causality != causality:
                problems.append(f"{p.name}: {name!r} is not an input")
        if suffix == "_ref.csv":
            if len(header) - 1 > 10:
                problems.append(f"{p.name}: more than 10 signals")
            if not (data[0, 0] == opts["StartTime"] and np.isclose(data[-1, 0], opts["StopTime"])):
                problems.append(f"{p.name}: does not span StartTime..StopTime")
    return problems


def fmpy_outside_band(model_dir: Path) -> dict[str, int]:
    """FMPy's simulate_fmu of the folder's FMU with its _in.csv and _ref.opt, against _ref.csv."""
    model = model_dir.name
    opts = read_ref_opt_file(str(model_dir / f"{model}_ref.opt"))
    ref = read_csv(str(model_dir / f"{model}_ref.csv"))
    inputs = read_csv(str(model_dir / f"{model}_in.csv"))
    res = simulate_fmu(str(model_dir / f"{model}.fmu"), start_time=opts["StartTime"], stop_time=opts["StopTime"],
                       output_interval=opts["StepSize"], input=inputs, output=list(ref.dtype.names[1:]))
    out = {}
    for name in ref.dtype.names[1:]:
        _, _, _, i_out = validate_signal(res["time"], res[name], ref["time"], ref[name])
        out[name] = int(np.count_nonzero(i_out))
    return out


def test_the_layout_has_both_fmus_of_both_versions(exported):
    got = {d.relative_to(exported).as_posix() for d in model_dirs(exported)}
    plat2, plat3 = crosscheck.platform_folder(2), crosscheck.platform_folder(3)
    want = {f"fmus/{v}/cs/{p}/rled-fmu/0.1.0/{m}" for v, p in (("2.0", plat2), ("3.0", plat3)) for m in MODELS}
    assert got == want
    for d in model_dirs(exported):
        assert sorted(f.name for f in d.iterdir()) == sorted(
            [f"{d.name}.fmu", f"{d.name}_in.csv", f"{d.name}_ref.csv", f"{d.name}_ref.opt", "ReadMe.md"])
        text = (d / "ReadMe.md").read_text()
        assert "## The closed loop" in text and "controller.u_P[1] -> plant.u_P[1]" in text


def test_every_folder_follows_the_cross_check_rules(exported):
    problems = [p for d in model_dirs(exported) for p in rule_problems(d, exported)]
    assert problems == []


def test_fmpy_reproduces_every_reference(exported):
    for d in model_dirs(exported):
        got = fmpy_outside_band(d)
        assert got and all(n == 0 for n in got.values()), (d, got)


def test_a_wrong_reference_fails(exported, tmp_path):
    src = next(d for d in model_dirs(exported) if d.name == "rled_plant")
    broken = tmp_path / src.relative_to(exported)
    shutil.copytree(src, broken)
    ref = broken / "rled_plant_ref.csv"
    lines = ref.read_text().splitlines()
    header, rows = lines[0], [r.split(",") for r in lines[1:]]
    col = header.split(",").index('"q[2]"')
    for r in rows[len(rows) // 2:]:  # the second half of q[2] off by 0.05 rad
        r[col] = repr(float(r[col]) + 0.05)
    ref.write_text("\n".join([header, *(",".join(r) for r in rows)]) + "\n")
    got = fmpy_outside_band(broken)
    assert got["q[2]"] > 0 and all(n == 0 for k, n in got.items() if k != "q[2]")
    # a name the FMU does not have breaks the rules
    ref.write_text(ref.read_text().replace('"q[2]"', '"q2"', 1))
    assert any("'q2' does not exist" in p for p in rule_problems(broken, tmp_path))


def test_an_fmu_without_a_reference_experiment_is_refused(tmp_path, capsys):
    import zipfile
    from harness.system import paths
    stripped = tmp_path / "rled_plant.fmu"
    with zipfile.ZipFile(paths.DEFAULT_PLANT) as src, zipfile.ZipFile(stripped, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("extra/"):
                dst.writestr(item, src.read(item.filename))
    rc = cli.main(["crosscheck", "-o", str(tmp_path / "out"), "--plant", str(stripped)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no reference experiment" in err[0]
