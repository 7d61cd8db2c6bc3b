"""modelDescription.xml and the C variable table agree, and the FMU rebuilds from its sources/.

Both sides are parsed here independently of the generator (fmu_src/tools/mdgen.py): the XML with
ElementTree, the C table `<id>_vars.h` with regular expressions. The plant's interface is also
checked against the names, units and start values that the paper fixes (Section IV).
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
from fmpy.fmi2 import FMU2Slave

sys.path.insert(0, str(Path(__file__).resolve().parent))
from textbook import PAPER_TRUE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NO_LIMIT = 1e300  # the C table's "no min/max"

CAUSALITY_C = {"FMU_PARAMETER": "parameter", "FMU_CALCULATEDPARAMETER": "calculatedParameter",
               "FMU_INPUT": "input", "FMU_OUTPUT": "output", "FMU_LOCAL": "local"}
VARIABILITY_C = {"FMU_FIXED": "fixed", "FMU_TUNABLE": "tunable", "FMU_CONTINUOUS": "continuous"}


@dataclass(frozen=True)
class VarRow:
    name: str
    vr: int
    causality: str
    variability: str
    start: float | None
    min: float | None
    max: float | None
    positive: bool = False


@dataclass(frozen=True)
class FmuFiles:
    ident: str
    fmu: Path

    def read(self, member: str) -> str:
        with zipfile.ZipFile(self.fmu) as z:
            return z.read(member).decode()

    def names(self) -> list[str]:
        with zipfile.ZipFile(self.fmu) as z:
            return z.namelist()


@pytest.fixture(params=["plant", "controller"])
def fmu_files(request: pytest.FixtureRequest, plant_path: Path, controller_path: Path) -> FmuFiles:
    return {"plant": FmuFiles("rled_plant", plant_path),
            "controller": FmuFiles("oya_controller", controller_path)}[request.param]


# ---------------------------------------------------------------- independent parsers


def opt_float(text: str | None) -> float | None:
    return None if text is None else float(text)


def parse_xml(xml: str) -> tuple[ET.Element, list[VarRow]]:
    root = ET.fromstring(xml)
    rows = []
    for sv in root.find("ModelVariables").findall("ScalarVariable"):
        real = sv.find("Real")
        assert real is not None, f"{sv.get('name')}: only Real variables are expected"
        rows.append(VarRow(name=sv.get("name"), vr=int(sv.get("valueReference")),
                           causality=sv.get("causality", "local"), variability=sv.get("variability", "continuous"),
                           start=opt_float(real.get("start")), min=opt_float(real.get("min")),
                           max=opt_float(real.get("max"))))
    return root, rows


C_NUMBER = r"[-+]?(?:\d+\.?\d*(?:[eE][-+]?\d+)?|inf|nan)"
C_ROW = re.compile(r'\{\s*"([^"]+)"\s*,\s*(FMU_\w+)\s*,\s*(FMU_\w+)\s*,\s*(' + C_NUMBER + r')\s*,\s*(' + C_NUMBER
                   + r')\s*,\s*(' + C_NUMBER + r')\s*,\s*([01])\s*\}')


def parse_header(text: str) -> tuple[dict[str, str], dict[str, int], list[VarRow]]:
    defines = dict(re.findall(r'^#define\s+(\w+)\s+(.+?)\s*$', text, flags=re.M))
    vr_defines = {k[3:]: int(v) for k, v in defines.items() if k.startswith("VR_")}
    table = re.search(r"MODEL_VARS\s*\[\s*N_VARS\s*\]\s*=\s*\{(.*?)\n\};", text, flags=re.S)
    assert table, "no MODEL_VARS table in the header"
    body = table.group(1)
    rows = []
    for i, m in enumerate(C_ROW.finditer(body)):
        name, caus, var, start, lo, hi, pos = m.groups()
        rows.append(VarRow(name=name, vr=i, causality=CAUSALITY_C[caus], variability=VARIABILITY_C[var],
                           start=float(start), min=float(lo), max=float(hi), positive=pos == "1"))
    assert len(rows) == body.count('{"'), "a table row did not parse"
    return defines, vr_defines, rows


def c_ident(name: str) -> str:
    return name.replace("[", "_").replace("]", "").replace(".", "_")


# ---------------------------------------------------------------- XML <-> C


def test_xml_and_c_table_agree(fmu_files: FmuFiles) -> None:
    root, xml_rows = parse_xml(fmu_files.read("modelDescription.xml"))
    defines, vr_defines, c_rows = parse_header(fmu_files.read(f"sources/{fmu_files.ident}_vars.h"))
    assert len(xml_rows) == len(c_rows) == int(defines["N_VARS"]) > 0
    assert defines["MODEL_GUID"] == f'"{root.get("guid")}"'
    cs = root.find("CoSimulation")
    assert defines["MODEL_IDENTIFIER_STR"] == f'"{cs.get("modelIdentifier")}"' == f'"{fmu_files.ident}"'
    for x, c in zip(xml_rows, c_rows):
        where = f"{fmu_files.ident}: {x.name}"
        assert x.name == c.name, where
        assert x.vr == c.vr, f"{where}: value reference {x.vr} in the XML, position {c.vr} in C"
        assert vr_defines[c_ident(x.name)] == x.vr, where
        assert x.causality == c.causality, where
        assert x.variability == c.variability, where
        if x.start is None:
            assert x.causality in ("output", "calculatedParameter", "local"), where
            assert c.start == 0.0, where
        else:
            assert x.start == c.start, f"{where}: start {x.start} (XML) != {c.start} (C)"
        assert (x.min if x.min is not None else -NO_LIMIT) == c.min, f"{where}: min {x.min} != {c.min}"
        assert (x.max if x.max is not None else NO_LIMIT) == c.max, f"{where}: max {x.max} != {c.max}"
        if c.positive:
            assert x.min == 0.0, f"{where}: a positive variable must show min=0 in the XML"
    assert set(vr_defines) == {c_ident(x.name) for x in xml_rows}


def test_header_in_build_tree_is_the_shipped_one(fmu_files: FmuFiles) -> None:
    built = ROOT / "build" / fmu_files.ident / "fmu" / "sources" / f"{fmu_files.ident}_vars.h"
    if not built.is_file():
        pytest.skip(f"{built} not built")
    assert built.read_text() == fmu_files.read(f"sources/{fmu_files.ident}_vars.h")


def test_parsers_see_a_disagreement() -> None:
    """Negative control for the comparison: a changed start value in the C table is detected."""
    xml = ('<fmiModelDescription guid="g"><ModelVariables><ScalarVariable name="a" valueReference="0" '
           'causality="parameter" variability="fixed"><Real start="1.5" min="0.0"/></ScalarVariable>'
           '</ModelVariables></fmiModelDescription>')
    header = ('#define N_VARS 1\n#define VR_a 0\nstatic const fmu_var_t MODEL_VARS[N_VARS] = {\n'
              '    {"a", FMU_PARAMETER, FMU_FIXED, 1.25, 0.0, 1e+300, 0},\n};\n')
    (_, [x]), (_, _, [c]) = parse_xml(xml), parse_header(header)
    assert (x.name, x.vr, x.causality, x.variability, x.min) == (c.name, c.vr, c.causality, c.variability, c.min)
    assert x.start != c.start and x.max is None and c.max == NO_LIMIT


# ---------------------------------------------------------------- the plant's interface


PLANT_INPUTS = {"u_P[1]": "V", "u_P[2]": "V", "tau_dist[1]": "N.m", "tau_dist[2]": "N.m"}
PLANT_OUTPUTS = {"q[1]": "rad", "q[2]": "rad", "q_dot[1]": "rad/s", "q_dot[2]": "rad/s",
                 "I_P[1]": "A", "I_P[2]": "A", "u_hold[1]": "V", "u_hold[2]": "V",
                 "u_applied[1]": "V", "u_applied[2]": "V", "q_m[1]": "rad", "q_m[2]": "rad",
                 "I_m[1]": "A", "I_m[2]": "A"}
DRIVE = {"u_max", "encoder_bits", "current_noise", "noise_seed"}   # the drive's parameters
FEEDTHROUGH = {"u_applied[1]": "u_P[1]", "u_applied[2]": "u_P[2]"}  # the amplifier's clamp


def test_plant_names_units_and_structure(plant_path: Path) -> None:
    root = ET.fromstring(FmuFiles("rled_plant", plant_path).read("modelDescription.xml"))
    assert root.get("variableNamingConvention") == "structured"
    cs = root.find("CoSimulation")
    for attr in ("canHandleVariableCommunicationStepSize", "canGetAndSetFMUstate", "canSerializeFMUstate"):
        assert cs.get(attr) == "true", attr
    svs = root.find("ModelVariables").findall("ScalarVariable")
    by_name = {sv.get("name"): sv for sv in svs}
    for name, unit in {**PLANT_INPUTS, **PLANT_OUTPUTS}.items():
        assert by_name[name].find("Real").get("unit") == unit, name
    for name, sv in by_name.items():
        want = "input" if name in PLANT_INPUTS else "output" if name in PLANT_OUTPUTS else \
            "calculatedParameter" if name == "h_substep" else "parameter"
        assert sv.get("causality") == want, name
        assert sv.find("Real").get("unit"), f"{name} has no unit"
        assert sv.get("description"), f"{name} has no description"
    for name in ("q[1]", "q[2]", "q0[1]", "q0[2]", "q_m[1]", "q_m[2]"):
        assert by_name[name].find("Real").get("displayUnit") == "deg", name
    params = set(by_name) - set(PLANT_INPUTS) - set(PLANT_OUTPUTS) - {"h_substep"}
    assert params == set(PAPER_TRUE) | {"q0[1]", "q0[2]", "h_max"} | DRIVE
    index = {i + 1: sv.get("name") for i, sv in enumerate(svs)}
    outputs = root.find("ModelStructure").find("Outputs").findall("Unknown")
    assert sorted(index[int(u.get("index"))] for u in outputs) == sorted(PLANT_OUTPUTS)
    for u in outputs:  # no direct feedthrough but the amplifier's clamp of its own input
        name = index[int(u.get("index"))]
        want = "" if name not in FEEDTHROUGH else str(1 + [sv.get("name") for sv in svs].index(FEEDTHROUGH[name]))
        assert u.get("dependencies") == want, name
    initial = {index[int(u.get("index"))] for u in root.find("ModelStructure").find("InitialUnknowns")}
    assert set(PLANT_OUTPUTS) | {"h_substep"} <= initial  # a calculated parameter is an initial unknown


def test_plant_start_values_are_the_papers_true_values(plant_path: Path) -> None:
    _, rows = parse_xml(FmuFiles("rled_plant", plant_path).read("modelDescription.xml"))
    start = {r.name: r.start for r in rows}
    for name, value in PAPER_TRUE.items():
        assert start[name] == pytest.approx(value, rel=1e-15), name
    assert start["q0[1]"] == pytest.approx(math.radians(65.0), rel=1e-15)
    assert start["q0[2]"] == pytest.approx(math.radians(-40.0), rel=1e-15)
    for name in PLANT_INPUTS:
        assert start[name] == 0.0


# ---------------------------------------------------------------- rebuilding from sources/


def source_files(fmu_files: FmuFiles) -> list[str]:
    root = ET.fromstring(fmu_files.read("modelDescription.xml"))
    return [f.get("name") for f in root.find("CoSimulation").find("SourceFiles").findall("File")]


def test_source_files_are_shipped(fmu_files: FmuFiles) -> None:
    listed = source_files(fmu_files)
    names = fmu_files.names()
    assert listed
    for f in listed:
        assert f"sources/{f}" in names, f"{f} is listed in <SourceFiles> but not in sources/"
    shipped_c = {n[len("sources/"):] for n in names if n.startswith("sources/") and n.endswith(".c")}
    assert shipped_c == set(listed), "every shipped .c file must be listed (and only those)"


def rebuilt_copy(fmu_files: FmuFiles, dest: Path) -> Path:
    """The FMU unzipped with its binary replaced by one compiled from sources/ alone."""
    with zipfile.ZipFile(fmu_files.fmu) as z:
        z.extractall(dest)
    so = dest / "binaries" / "linux64" / f"{fmu_files.ident}.so"
    so.unlink()
    src = dest / "sources"
    cmd = ["gcc", "-shared", "-fPIC", *[str(src / f) for f in source_files(fmu_files)], "-I", str(src),
           "-lm", "-o", str(so)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert so.is_file()
    return dest


def guid_and_vr(unzip: Path) -> tuple[str, dict[str, int]]:
    root, rows = parse_xml((unzip / "modelDescription.xml").read_text())
    return root.get("guid"), {r.name: r.vr for r in rows}


Scenario = Callable[[FMU2Slave, dict[str, int]], list[float]]


def plant_scenario(s: FMU2Slave, vr: dict[str, int]) -> list[float]:
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    u_hold = s.getReal([vr["u_hold[1]"], vr["u_hold[2]"]])
    s.setReal([vr["u_P[1]"], vr["u_P[2]"]], [u_hold[0] + 5.0, u_hold[1] - 3.0])
    s.exitInitializationMode()
    out: list[float] = []
    outputs = [vr[n] for n in PLANT_OUTPUTS]
    t = 0.0
    for _ in range(100):
        s.doStep(t, 1e-3)
        t += 1e-3
        out += s.getReal(outputs)
    return out


def controller_scenario(s: FMU2Slave, vr: dict[str, int]) -> list[float]:
    s.setupExperiment(startTime=0.0)
    s.setReal([vr["u_bar[1]"], vr["u_bar[2]"]], [9.7, 2.3])
    s.enterInitializationMode()
    s.setReal([vr[n] for n in ("q[1]", "q[2]", "I_P[1]", "I_P[2]", "q_d[1]", "q_d[2]")],
              [1.134, -0.698, 4.04, 0.96, 1.047, -0.785])
    s.exitInitializationMode()
    out: list[float] = []
    outputs = [vr[n] for n in ("u_P[1]", "u_P[2]", "s_hat[1]", "s_hat[2]")]
    t = 0.0
    for k in range(200):
        s.setReal([vr["q[1]"], vr["I_P[2]"]], [1.134 - 1e-4 * k, 0.96 + 1e-3 * k])
        s.doStep(t, 1e-5)
        t += 1e-5
        out += s.getReal(outputs)
    return out


SCENARIOS: dict[str, Scenario] = {"rled_plant": plant_scenario, "oya_controller": controller_scenario}


def run_scenario(unzip: Path, ident: str, name: str) -> list[float]:
    guid, vr = guid_and_vr(unzip)
    s = FMU2Slave(guid=guid, unzipDirectory=str(unzip), modelIdentifier=ident, instanceName=name)
    s.instantiate()
    try:
        return SCENARIOS[ident](s, vr)
    finally:
        s.freeInstance()


def test_rebuilt_from_sources_equals_shipped(fmu_files: FmuFiles, tmp_path: Path) -> None:
    if shutil.which("gcc") is None:
        pytest.fail("gcc is required (the README's prerequisites)")
    shipped = tmp_path / "shipped"
    with zipfile.ZipFile(fmu_files.fmu) as z:
        z.extractall(shipped)
    rebuilt = rebuilt_copy(fmu_files, tmp_path / "rebuilt")
    a = run_scenario(shipped, fmu_files.ident, "shipped")
    b = run_scenario(rebuilt, fmu_files.ident, "rebuilt")
    assert len(a) == len(b) > 0
    assert all(math.isfinite(v) for v in a)
    assert len(set(a)) > 10  # the scenario exercises the model, not constants
    assert [v.hex() for v in a] == [v.hex() for v in b]


# ---------------------------------------------------------------- initial dependencies


def initial_unknowns(xml: str) -> dict[str, list[str] | None]:
    """Each initial unknown's declared knowns, by name (None when the attribute is missing)."""
    root, rows = parse_xml(xml)
    index = {i + 1: r.name for i, r in enumerate(rows)}
    out: dict[str, list[str] | None] = {}
    for u in root.find("ModelStructure").find("InitialUnknowns").findall("Unknown"):
        deps = u.get("dependencies")
        out[index[int(u.get("index"))]] = None if deps is None else [index[int(d)] for d in deps.split()]
    return out


def test_initial_dependencies_are_declared(fmu_files: FmuFiles) -> None:
    """Every initial unknown says what it depends on (no attribute would mean every known, an
    algebraic loop through the plant at initialisation for OMSimulator), only on knowns; the
    plant's outputs on no input; the controller's u_P on all of its inputs."""
    xml = fmu_files.read("modelDescription.xml")
    _, rows = parse_xml(xml)
    caus = {r.name: r.causality for r in rows}
    unknowns = initial_unknowns(xml)
    assert unknowns
    for name, deps in unknowns.items():
        assert deps is not None, f"{name}: no dependencies attribute"
        assert all(caus[d] in ("input", "parameter") for d in deps), (name, deps)
    inputs = {n for n, c in caus.items() if c == "input"}
    if fmu_files.ident == "rled_plant":
        for name in ("q[1]", "q[2]", "q_dot[1]", "I_P[2]", "u_hold[1]", "h_substep"):
            assert not inputs & set(unknowns[name]), name
        assert unknowns["q[1]"] == ["q0[1]", "q0[2]"] and unknowns["q_dot[2]"] == []
    else:
        assert inputs <= set(unknowns["u_P[1]"])
        assert unknowns["int_s_hat[1]"] == []


def test_initial_dependencies_are_true(fmu_files: FmuFiles, make_fmu) -> None:  # noqa: ANN001
    """In initialisation mode, changing an input an initial unknown is declared independent of
    leaves it bitwise unchanged (and some declared dependency does change it: the check can see)."""
    kind = "plant" if fmu_files.ident == "rled_plant" else "controller"
    unknowns = initial_unknowns(fmu_files.read("modelDescription.xml"))
    f = make_fmu(kind)
    f.slave.setupExperiment(startTime=0.0)
    f.slave.enterInitializationMode()
    names = sorted(unknowns)
    _, rows = parse_xml(fmu_files.read("modelDescription.xml"))
    inputs = [r.name for r in rows if r.causality == "input"]
    changed_some = False
    for x in inputs:
        before = f.get(names)
        x0 = f.get([x])[0]
        f.set({x: x0 + 0.25})
        after = f.get(names)
        f.set({x: x0})
        for n, b, a in zip(names, before, after):
            if x not in unknowns[n]:
                assert a == b, f"{n} changed with {x}, which it is declared independent of"
            elif a != b:
                changed_some = True
    assert changed_some or kind == "plant"
