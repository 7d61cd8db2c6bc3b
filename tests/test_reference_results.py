"""The reference results inside the four FMUs (layered standard fmi-ls-ref,
fmu_src/tools/reference_results.py): the manifest lists files that are in the archive, FMPy's
simulate_fmu of each FMU's DefaultExperiment with its packaged inputs reproduces the packaged
result (bitwise on this platform, and inside fmpy.util.validate_signal's band), a broken reference
fails that comparison, and two builds write the same bytes."""
from __future__ import annotations

import posixpath
import re
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.util import read_csv, validate_signal
from lxml import etree

ROOT = Path(__file__).resolve().parents[1]
FMUS = ["rled_plant.fmu", "oya_controller.fmu", "rled_plant_fmi3.fmu", "oya_controller_fmi3.fmu"]
EXTRA = "extra/org.fmi-standard.fmi-ls-ref/"
NS = "{http://fmi-standard.org/fmi-ls-manifest}"
# the role pattern of fmi3LayeredStandardReferenceManifest.xsd (modelica/fmi-ls-ref)
ROLE = re.compile(r"(document|requirement|specification|model|parameter|system|testcase|"
                  r"experiment(/(smoke-test|validation|uncertainty-analysis))?|result|method|rationale|report|"
                  r"request|delivery|configuration|signature|serialized-state(/.*)?|meta-data|other)")


def packaged(fmu: Path) -> tuple[dict[str, bytes], Any]:
    with zipfile.ZipFile(fmu) as z:
        files = {n: z.read(n) for n in z.namelist() if n.startswith(EXTRA) or n.startswith("documentation/")}
    return files, etree.fromstring(files[EXTRA + "fmi-ls-manifest.xml"])


def csv_of(data: bytes, tmp: Path, name: str) -> np.ndarray:
    p = tmp / name
    p.write_bytes(data)
    return read_csv(str(p))


def reproduce(fmu: Path, tmp: Path) -> tuple[np.ndarray, np.ndarray]:
    """(fmpy's result now, the packaged reference)."""
    files, root = packaged(fmu)
    ident = read_model_description(str(fmu)).coSimulation.modelIdentifier
    inputs = csv_of(files[f"{EXTRA}{ident}_in.csv"], tmp, "in.csv")
    ref = csv_of(files[f"{EXTRA}{ident}_ref.csv"], tmp, "ref.csv")
    exp = read_model_description(str(fmu)).defaultExperiment
    res = simulate_fmu(str(fmu), start_time=0.0, stop_time=float(exp.stopTime), output_interval=float(exp.stepSize),
                       input=inputs, output=list(ref.dtype.names[1:]))
    return res, ref


def outside_band(res: np.ndarray, ref: np.ndarray) -> dict[str, int]:
    out = {}
    for name in ref.dtype.names[1:]:
        _, _, _, i_out = validate_signal(res["time"], res[name], ref["time"], ref[name])
        out[name] = int(np.count_nonzero(i_out))
    return out


@pytest.mark.parametrize("name", FMUS)
def test_the_manifest_lists_the_files_in_the_archive(name):
    fmu = ROOT / "dist" / name
    files, root = packaged(fmu)
    assert root.tag == "fmiReferences"
    assert root.get(f"{NS}fmi-ls-name") == "org.fmi-standard.fmi-ls-ref"
    assert root.get(f"{NS}fmi-ls-version") == "1.0.0-alpha.1"
    assert root.get(f"{NS}fmi-ls-description") == ("Layered Standard providing information on related files "
                                                   "included in an FMU.")
    related = root.findall("Related")
    assert {r.get("role") for r in related} >= {"result", "testcase"}
    for r in related:
        assert ROLE.fullmatch(r.get("role")), r.get("role")
        target = posixpath.normpath(EXTRA + r.get("source"))  # relative to the manifest's folder
        assert target in files, (r.get("source"), sorted(files))
    ref = next(r for r in related if r.get("role") == "result").get("source")
    header = files[EXTRA + ref].decode().splitlines()[0].split(",")
    md = read_model_description(str(fmu))
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert header[0] == '"time"' and 1 <= len(header) - 1 <= 10
    assert all(h.startswith('"') and h.endswith('"') and h[1:-1] in outputs for h in header[1:])


@pytest.mark.parametrize("name", FMUS)
def test_fmpy_reproduces_the_packaged_result(name, tmp_path):
    res, ref = reproduce(ROOT / "dist" / name, tmp_path)
    assert len(ref) > 100 and np.array_equal(res["time"], ref["time"])
    assert outside_band(res, ref) == {n: 0 for n in ref.dtype.names[1:]}
    for n in ref.dtype.names[1:]:  # the same binary on the same platform: the same doubles
        assert np.array_equal(res[n], ref[n]), n


def test_a_broken_reference_fails_the_comparison(tmp_path):
    res, ref = reproduce(ROOT / "dist" / "rled_plant.fmu", tmp_path)
    broken = ref.copy()
    late = broken["time"] > 0.5
    broken["q_dot[1]"][late] = broken["q_dot[1]"][late] * 1.5 + 0.05
    got = outside_band(res, broken)
    assert got["q_dot[1]"] > 0 and all(v == 0 for k, v in got.items() if k != "q_dot[1]")


def test_two_builds_write_the_same_reference_bytes(tmp_path):
    """Deterministic: a build from scratch (its own build folder) twice, the extra files equal."""
    got = []
    for i in range(2):
        r = subprocess.run([sys.executable, "-m", "fmu_src.tools.build_fmus", "--native-only", "--only", "plant",
                            "--build", str(tmp_path / f"b{i}"), "--dist", str(tmp_path / f"d{i}")],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        got.append({n: b for n, b in packaged(tmp_path / f"d{i}" / "rled_plant.fmu")[0].items()})
    assert got[0] == got[1]
    assert got[0] == packaged(ROOT / "dist" / "rled_plant.fmu")[0]
