"""Hostile FMU archives: the harness refuses each with one line and exit 2 before extracting it,
and writes nothing outside its extraction folder, which it removes when it ends; a campaign
worker refuses the same bytes (harness/system/fmu.py: check_archive, check_binary;
harness/campaign/worker.py: FmuBlob.path).

Each archive is the built plant FMU with one thing changed. Every run has its own TMPDIR (where
the extraction folders go), inside a folder that holds nothing else, so "nothing outside" is a
listing of that folder."""
from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Callable

import pytest

from harness.campaign.worker import FmuBlob
from harness.system import fmu as fmu_mod
from harness.system.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
PLANT = ROOT / "dist" / "rled_plant.fmu"
PLANT3 = ROOT / "dist" / "rled_plant_fmi3.fmu"
LAUGHS = ('<?xml version="1.0"?>\n<!DOCTYPE fmiModelDescription [\n <!ENTITY a "aaaaaaaaaa">\n'
          + "".join(f' <!ENTITY {chr(98 + i)} "{("&" + chr(97 + i) + ";") * 10}">\n' for i in range(8))
          + ']>\n<fmiModelDescription fmiVersion="2.0" modelName="&i;" guid="x"/>\n')


def rebuilt(src: Path, dst: Path, drop: Callable[[str], bool] = lambda n: False,
            replace: dict[str, bytes] | None = None, extra: Callable[[zipfile.ZipFile], None] | None = None) -> Path:
    """src's entries (but those `drop` names, and `replace`'s new contents) and what `extra` adds."""
    replace = replace or {}
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as out:
        for info in z.infolist():
            if not drop(info.filename):
                out.writestr(info, replace.get(info.filename, z.read(info)))
        if extra is not None:
            extra(out)
    return dst


def add(name: str, data: bytes = b"pwned\n", mode: int | None = None) -> Callable[[zipfile.ZipFile], None]:
    def go(z: zipfile.ZipFile) -> None:
        info = zipfile.ZipInfo(name)
        if mode is not None:
            info.external_attr = mode << 16
        info.compress_type = zipfile.ZIP_DEFLATED
        z.writestr(info, data)
    return go


def zeros(name: str, size: int) -> Callable[[zipfile.ZipFile], None]:
    """An entry of `size` zero bytes (deflated to about size / 1000)."""
    def go(z: zipfile.ZipFile) -> None:
        with z.open(zipfile.ZipInfo(name), "w", force_zip64=True) as f:
            block = bytes(1 << 20)
            for _ in range(size >> 20):
                f.write(block)
            f.write(bytes(size & ((1 << 20) - 1)))
    return go


def cases(tmp: Path) -> dict[str, tuple[Path, str, dict[str, str]]]:
    """name -> (archive, words of the one line, extra environment)."""
    d = tmp / "archives"
    d.mkdir()
    md = zipfile.ZipFile(PLANT).read("modelDescription.xml").decode()
    doctype = md.replace("<fmiModelDescription", '<!DOCTYPE fmiModelDescription [ <!ENTITY e SYSTEM '
                         '"file:///etc/passwd"> ]>\n<fmiModelDescription', 1)
    return {
        "over_200MB": (rebuilt(PLANT, d / "big.fmu", extra=zeros("resources/zeros.bin", 201 << 20)),
                       "unpacks to more than 209715200 bytes", {}),
        "over_a_lower_limit": (rebuilt(PLANT, d / "medium.fmu", extra=zeros("resources/zeros.bin", 2 << 20)),
                               "unpacks to more than 1000000 bytes", {"HARNESS_FMU_MAX_BYTES": "1000000"}),
        "dotdot": (rebuilt(PLANT, d / "dotdot.fmu", extra=add("resources/../../../escaped.txt")),
                   "points outside its folder", {}),
        "absolute": (rebuilt(PLANT, d / "absolute.fmu", extra=add(str(tmp / "absolute.txt"))),
                     "points outside its folder", {}),
        "symlink": (rebuilt(PLANT, d / "symlink.fmu", extra=add("resources/link", b"../../../../etc/passwd",
                                                                stat.S_IFLNK | 0o777)),
                    "is a symbolic link", {}),
        "doctype_external_entity": (rebuilt(PLANT, d / "xxe.fmu", replace={"modelDescription.xml": doctype.encode()}),
                                    "has a DOCTYPE", {}),
        "entity_expansion": (rebuilt(PLANT, d / "laughs.fmu", replace={"modelDescription.xml": LAUGHS.encode()}),
                             "has a DOCTYPE", {}),
        "entity_expansion_utf16": (rebuilt(PLANT, d / "laughs16.fmu", replace={
            "modelDescription.xml": LAUGHS.replace('"1.0"?>', '"1.0" encoding="UTF-16"?>').encode("utf-16")}),
                                   "has a DOCTYPE", {}),
        "no_binary_for_this_platform": (rebuilt(PLANT, d / "nobinary.fmu", drop=lambda n: n.startswith("binaries/")),
                                        "no binary for this platform", {}),
        "fmi3_no_binary_for_this_platform": (rebuilt(PLANT3, d / "nobinary3.fmu",
                                                     drop=lambda n: n.startswith("binaries/x86_64-linux/")),
                                             "binaries/x86_64-linux/rled_plant.so missing", {}),
    }


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, str, dict[str, str]]]:
    return cases(tmp_path_factory.mktemp("hostile"))


def run_paper(plant: Path, sandbox: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    """`python -m harness paper` on a short case with that plant, TMPDIR and OUT in sandbox."""
    (sandbox / "tmp").mkdir(parents=True)
    return subprocess.run([sys.executable, "-m", "harness", "paper", "--T", "0.01", "--betas", "2", "--cases",
                           "caption", "--no-check", "--no-progress", "--plant", str(plant), "-o",
                           str(sandbox / "out")], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(sandbox / "tmp"), **env})


def listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize("name", ["over_200MB", "over_a_lower_limit", "dotdot", "absolute", "symlink",
                                  "doctype_external_entity", "entity_expansion", "entity_expansion_utf16",
                                  "no_binary_for_this_platform", "fmi3_no_binary_for_this_platform"])
def test_a_hostile_archive_is_one_line_exit_2_and_writes_nothing(hostile, tmp_path, name):
    archive, words, env = hostile[name]
    outside = sorted(p.name for p in tmp_path.parent.iterdir())
    r = run_paper(archive, tmp_path / "box", env)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and str(archive) in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    # nothing extracted (no folder left in TMPDIR), nothing written outside the sandbox
    assert listing(tmp_path / "box" / "tmp") == []
    assert sorted(p.name for p in tmp_path.parent.iterdir()) == outside
    assert not (tmp_path / "absolute.txt").exists()
    assert not list(tmp_path.parent.rglob("escaped.txt"))   # '../../../' from the extraction folder: box/


def test_the_extraction_folder_is_removed_when_the_run_ends(tmp_path):
    r = run_paper(PLANT, tmp_path / "box", {})
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "box" / "out" / "caption_beta2.csv").is_file()
    assert listing(tmp_path / "box" / "tmp") == []


def test_the_limit_is_the_documented_default_and_a_bad_override_is_one_line(tmp_path, monkeypatch):
    monkeypatch.delenv("HARNESS_FMU_MAX_BYTES", raising=False)
    assert fmu_mod.max_unpacked_bytes() == 200 * 1024 * 1024
    r = run_paper(PLANT, tmp_path / "box", {"HARNESS_FMU_MAX_BYTES": "lots"})
    assert r.returncode == 2 and "HARNESS_FMU_MAX_BYTES" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["over_200MB", "dotdot", "symlink", "entity_expansion", "no_binary_for_this_platform",
                                  "fmi3_no_binary_for_this_platform"])
def test_a_campaign_worker_refuses_the_same_bytes_before_writing_them(hostile, tmp_path, monkeypatch, name):
    archive, words, _ = hostile[name]
    monkeypatch.setenv("HARNESS_FMU_CACHE", str(tmp_path / "cache"))
    blob = FmuBlob.of(archive)
    with pytest.raises(InputError, match=words):
        blob.path()
    assert not (tmp_path / "cache").exists() or listing(tmp_path / "cache") == []


def test_a_campaign_worker_refuses_bytes_that_are_not_the_ones_sent(tmp_path, monkeypatch):
    monkeypatch.setenv("HARNESS_FMU_CACHE", str(tmp_path / "cache"))
    good = FmuBlob.of(PLANT)
    data = bytearray(good.data)
    data[len(data) // 2] ^= 1
    with pytest.raises(InputError, match="not the one sent"):
        FmuBlob(good.sha256, bytes(data)).path()
    # a cached file of that name with other bytes is replaced by the ones received
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / f"{good.sha256}.fmu").write_bytes(bytes(data))
    p = good.path()
    assert hashlib.sha256(p.read_bytes()).hexdigest() == good.sha256
