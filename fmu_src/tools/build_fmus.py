"""Build the project's FMUs: generate code and modelDescription.xml, compile, pack.

For each FMU: modelDescription/<spec>.toml -> modelDescription.xml + <id>_vars.h (mdgen),
fmu_src/model/rled.py -> rled_gen.c (CasADi), gcc -> binaries/linux64/<id>.so, and the sources/ folder
(so that a tool can rebuild the binary), zipped into <dist>/<id>.fmu.

    python -m fmu_src.tools.build_fmus [--dist dist] [--build build] [--sanitize]
"""
from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

from fmu_src.tools import casadi_codegen, mdgen

ROOT = Path(__file__).resolve().parents[2]

WARN = ["-Wall", "-Wextra", "-Werror"]
# CasADi's generated code leaves parameters unused (iw, w, mem); relax only that, only there.
GENERATED_WARN = WARN + ["-Wno-unused-parameter"]
GENERATED = {"rled_gen.c"}


@dataclass(frozen=True)
class FmuDef:
    spec: str            # modelDescription/<spec>.toml
    model_dir: str       # fmu_src/<model_dir>/ holds the model's own C files
    api: str = "fmi2"    # the FMI API file fmu_src/common/<api>_api.c around the version-neutral core


FMUS = [FmuDef("plant", "plant"), FmuDef("controller", "controller")]


def fmi_headers() -> Path:
    import fmpy
    return Path(fmpy.__file__).parent / "c-code"


def common_sources(fd: FmuDef) -> list[Path]:
    """fmu_src/common/'s files for this FMU: the neutral core and helpers, and only its own FMI API
    file (an fmi3_api.c beside fmi2_api.c would implement a different FMU's interface)."""
    own = f"{fd.api}_api.c"
    return [f for f in sorted((ROOT / "fmu_src" / "common").glob("*.[ch]"))
            if not (re.fullmatch(r"fmi\d+_api\.c", f.name) and f.name != own)]


def run(cmd: list[str]) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stdout + res.stderr)
        raise SystemExit(f"build failed: {' '.join(cmd)}")


def build_one(fd: FmuDef, build: Path, dist: Path, gen: Path, cflags: list[str]) -> Path:
    spec = mdgen.load_spec(ROOT / "modelDescription" / f"{fd.spec}.toml")
    ident = spec.fmu["modelIdentifier"]
    work = build / ident
    if work.exists():
        shutil.rmtree(work)
    src = work / "fmu" / "sources"
    bin_dir = work / "fmu" / "binaries" / "linux64"
    src.mkdir(parents=True)
    bin_dir.mkdir(parents=True)
    (work / "fmu" / "modelDescription.xml").write_text(mdgen.render_xml(spec))
    (src / f"{ident}_vars.h").write_text(mdgen.render_header(spec))
    (src / "fmu_log_categories.h").write_text(mdgen.render_log_header())
    # sources/: everything needed to rebuild, flat, including the FMI headers
    for f in common_sources(fd):
        shutil.copy(f, src)
    for f in (ROOT / "fmu_src" / fd.model_dir).glob("*.[ch]"):
        shutil.copy(f, src)
    for f in gen.glob("*.[ch]"):
        shutil.copy(f, src)
    for f in fmi_headers().glob("fmi2*.h"):
        shutil.copy(f, src)
    listed = set(spec.fmu["sources"])
    present = {f.name for f in src.glob("*.c")}
    if listed != present:
        raise SystemExit(f"{fd.spec}.toml lists sources {sorted(listed)} but the FMU has {sorted(present)}")
    objs = []
    for c in sorted(src.glob("*.c")):
        obj = work / (c.stem + ".o")
        flags = GENERATED_WARN if c.name in GENERATED else WARN
        run(["gcc", "-std=c11", "-O2", "-fPIC", "-fvisibility=hidden", *flags, *cflags,
             f"-I{src}", "-c", str(c), "-o", str(obj)])
        objs.append(str(obj))
    so = bin_dir / f"{ident}.so"
    run(["gcc", "-shared", *cflags, "-o", str(so), *objs, "-lm"])
    dist.mkdir(parents=True, exist_ok=True)
    fmu = dist / f"{ident}.fmu"
    tmp = fmu.with_suffix(".fmu.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted((work / "fmu").rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(work / "fmu").as_posix())
    tmp.replace(fmu)  # atomic: a half-written FMU never has the final name
    return fmu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=ROOT / "build", help="scratch folder")
    ap.add_argument("--dist", type=Path, default=ROOT / "dist", help="where the .fmu files go")
    ap.add_argument("--sanitize", action="store_true",
                    help="build with AddressSanitizer and UndefinedBehaviorSanitizer")
    ap.add_argument("--only", choices=[f.spec for f in FMUS], action="append",
                    help="build only this FMU (repeatable)")
    args = ap.parse_args(argv)
    cflags = ["-g", "-fsanitize=address,undefined,float-cast-overflow", "-fno-omit-frame-pointer",
              "-fno-sanitize-recover=undefined"] if args.sanitize else []
    gen = args.build / "gen"
    casadi_codegen.generate(gen)
    for fd in FMUS:
        if args.only and fd.spec not in args.only:
            continue
        if not (ROOT / "fmu_src" / fd.model_dir).is_dir() or not any((ROOT / "fmu_src" / fd.model_dir).glob("*.c")):
            continue
        print(f"built {build_one(fd, args.build, args.dist, gen, cflags)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
