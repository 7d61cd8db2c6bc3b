"""The repository as a newcomer meets it: the README's commands run as written in a copy of the
working tree, the build is incremental, the README's performance table is the bench's own output,
no text narrates how the project was developed, and the licence and citation are valid."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BENCH_JSON = ROOT / "docs" / "bench.json"
BENCH_BEGIN, BENCH_END = "<!-- bench --markdown --from docs/bench.json -->", "<!-- end of bench table -->"

# Commands of the README that the test does not run: the set-up itself (this suite runs after it,
# and .ci/run runs it on a fresh clone) and the cross-compiling build.
NOT_RUN = (re.compile(r"^\./build\.sh (run|test|dist)\b"),)


def text_files() -> list[Path]:
    """The repository's text files (tracked and new, not ignored), images and data excepted."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.split()
    skip = (".svg", ".png", ".fmu", ".so", ".json", ".csv")
    return [ROOT / f for f in out if not f.endswith(skip) and (ROOT / f).is_file()]


def shell_blocks(markdown: str) -> list[str]:
    """The commands of the ```sh blocks: one per line, comments dropped, backslash lines joined."""
    cmds: list[str] = []
    for block in re.findall(r"```sh\n(.*?)```", markdown, re.S):
        joined = re.sub(r"\s*\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                cmds.append(line)
    return cmds


# ------------------------------------------------------------------------- the README's commands

@pytest.fixture(scope="module")
def checkout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the working tree as a clone has it (tracked and new files, nothing ignored), with
    this environment's .venv, built by ./build.sh."""
    dest = tmp_path_factory.mktemp("checkout") / "rled-fmu"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for f in files:
        if (ROOT / f).is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, dest / f)
    (dest / ".venv").symlink_to(ROOT / ".venv")
    res = subprocess.run(["bash", "build.sh"], cwd=dest, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    return dest


def test_a_second_build_does_nothing(checkout: Path) -> None:
    """With nothing changed, ./build.sh rebuilds no FMU and no kernel: the archives keep their bytes
    and times; a changed input rebuilds exactly the FMUs it goes into."""
    dist = sorted((checkout / "dist").glob("*.fmu"))
    assert len(dist) == 4
    before = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in dist}
    kernels = {k: k.stat().st_mtime_ns for k in (checkout / "build" / "kernel").glob("*.so")}
    res = subprocess.run(["bash", "build.sh"], cwd=checkout, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("up to date") == 4 + 3, res.stdout
    assert {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in dist} == before
    assert {k: k.stat().st_mtime_ns for k in kernels} == kernels
    # the native archives hold the native binary and the sources
    with zipfile.ZipFile(checkout / "dist" / "rled_plant.fmu") as z:
        binaries = [n for n in z.namelist() if n.startswith("binaries/")]
        assert binaries == ["binaries/linux64/rled_plant.so"]
        assert "sources/plant_model.c" in z.namelist()
    # a change to the controller's C rebuilds the two controller FMUs only
    c = checkout / "fmu_src" / "controller" / "oya_eqs.c"
    c.write_text(c.read_text() + "\n/* changed */\n")
    res = subprocess.run(["bash", "build.sh"], cwd=checkout, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    built = sorted(Path(line.split()[-1]).name for line in res.stdout.splitlines() if line.startswith("built "))
    assert built == ["oya_controller.fmu", "oya_controller_fmi3.fmu"], res.stdout


def test_readme_commands_run_as_written(checkout: Path) -> None:
    """Every command of the README's shell blocks but the set-up ones, in order, from the copy."""
    cmds = shell_blocks(README.read_text())
    run = [c for c in cmds if not any(p.search(c) for p in NOT_RUN)]
    assert len(run) >= 5, cmds
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for cmd in run:
        res = subprocess.run(cmd, shell=True, cwd=checkout, capture_output=True, text=True, timeout=600, env=env)
        assert res.returncode == 0, f"README command failed (exit {res.returncode}): {cmd}\n{res.stderr[-2000:]}"


def test_shell_blocks_are_found() -> None:
    """Negative control of the extraction: comments, continuation lines and other languages."""
    md = "```sh\n# note\nfoo --a \\\n    --b   # why\n```\n```python\nbar()\n```\n```sh\nbaz\n```\n"
    assert shell_blocks(md) == ["foo --a --b", "baz"]


# ------------------------------------------------------------------------- the README itself

def test_readme_is_short() -> None:
    assert len(README.read_text().splitlines()) <= 200


def test_readme_performance_table_is_the_bench_output() -> None:
    from harness.tools import bench_markdown
    text = README.read_text()
    assert BENCH_BEGIN in text and BENCH_END in text
    block = text.split(BENCH_BEGIN, 1)[1].split(BENCH_END, 1)[0].strip("\n")
    res = json.loads(BENCH_JSON.read_text())
    assert block == bench_markdown.render(res).strip("\n")
    # the bench's CLI gives the same text
    out = subprocess.run([sys.executable, "-m", "harness", "bench", "--markdown", "--from", str(BENCH_JSON)],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.strip("\n") == block


def test_bench_markdown_is_a_table_and_escapes_pipes() -> None:
    from harness.tools import bench_markdown
    res = json.loads(BENCH_JSON.read_text())
    lines = [ln for ln in bench_markdown.render(res).splitlines() if ln.startswith("|")]
    cells = [len(re.split(r"(?<!\\)\|", ln)) for ln in lines]
    assert len(set(cells)) == 1 and len(lines) > 5
    assert bench_markdown.escape("max ||q||") == "max \\|\\|q\\|\\|"


# Words that date a measurement or point at a work item, as a lab notebook has them. Built from
# parts so that this file does not match itself.
HISTORY = [re.compile(p, re.I) for p in (
    r"\bthe " + r"issue\b", r"\bissues? #?\d", r"\bacceptance \d", r"\bacceptance criteri",
    r"(?<![\"'_])\bsess" + r"ions?\b(?![\"'_=])", r"\bfresh clone of [0-9a-f]{7}", r"\bcommit [0-9a-f]{7,40}\b",
    r"\bthe same " + r"day\b", r"\bon a (slow|busy|slower) " + r"day\b", r"\bearlier the same\b",
    r"\b(a|the) (later|previous|next) run of the bench\b",
)]


def history_hits(text: str) -> list[str]:
    return [m.group(0) for p in HISTORY for m in p.finditer(text)]


def test_no_text_narrates_the_development() -> None:
    me = Path(__file__).resolve()
    found = []
    for f in text_files():
        if f.resolve() == me:
            continue
        for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            for hit in history_hits(line):
                found.append(f"{f.relative_to(ROOT)}:{n}: {hit!r}")
    assert not found, "\n".join(found[:40])


def test_history_words_are_seen() -> None:
    """Negative control: the phrases the old README dated its measurements with are caught, and
    pytest's fixture scope is not."""
    for s in ("as the issue asks", "issue 14", "on a fresh clone of 1140115", "in the latest sess" "ion",
              "on a slow day", "acceptance 2 of", "Earlier the same day"):
        assert history_hits(s), s
    assert not history_hits('@pytest.fixture(scope="session")') and not history_hits("start_new_session=True")


# ------------------------------------------------------------------------- licence and citation

def test_licence_is_bsd_2_clause() -> None:
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("BSD 2-Clause License")
    assert "Redistributions in binary form must reproduce" in text


CFFCONVERT = "cffconvert==2.0.0"   # its wheel carries the Citation File Format's JSON schemas


def cff_schema(version: str, cache: Path) -> dict:
    """The Citation File Format schema of that version, from the cffconvert wheel on PyPI."""
    wheels = sorted(cache.glob("cffconvert-*.whl"))
    if not wheels:
        res = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--disable-pip-version-check",
                              "-q", "-d", str(cache), CFFCONVERT], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, f"cannot download {CFFCONVERT} from PyPI: {res.stderr[-500:]}"
        wheels = sorted(cache.glob("cffconvert-*.whl"))
    with zipfile.ZipFile(wheels[0]) as z:
        return json.loads(z.read(f"cffconvert/schemas/{version}/schema.json"))


def test_citation_validates_against_the_cff_schema() -> None:
    import jsonschema
    import yaml
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    cache = ROOT / "build" / "cffconvert"
    cache.mkdir(parents=True, exist_ok=True)
    schema = cff_schema(cff["cff-version"], cache)
    jsonschema.validate(cff, schema)
    # the validation does see a wrong file
    broken = {k: v for k, v in cff.items() if k != "authors"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, schema)
    # the paper is named, and the version is the FMUs'
    assert any("Electrically Driven Robot Manipulators" in r["title"] for r in cff["references"])
    for spec in ("plant", "controller"):
        toml = tomllib.loads((ROOT / "modelDescription" / f"{spec}.toml").read_text())
        assert toml["fmu"]["version"] == str(cff["version"])
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"] == str(cff["version"])


def test_harness_without_its_environment_says_how_to_run_it() -> None:
    """A Python without the requirements (-S: no site-packages) gets one line naming .venv/bin/python."""
    res = subprocess.run([sys.executable, "-S", "-m", "harness", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and ".venv/bin/python -m harness" in lines[0] and "No module named" in lines[0], res.stderr
