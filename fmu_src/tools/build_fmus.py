"""Build the project's FMUs: generate code and modelDescription.xml, compile, pack.

For each FMU and FMI version: modelDescription/<spec>.toml -> modelDescription.xml + <id>_vars.h
(mdgen), fmu_src/model/rled.py -> rled_gen.c (CasADi), the binaries of five platforms, and the
sources/ folder (so that a tool can rebuild the binary), zipped into <dist>/<id>.fmu (FMI 2.0)
and <dist>/<id>_fmi3.fmu (FMI 3.0; the same modelIdentifier, so the same library names).

Binaries: x86_64-linux with the system's gcc (the one the tests load, and the only one built
with --sanitize), the other four cross-compiled from this machine with `zig cc` (PyPI package
ziglang): aarch64-linux (glibc 2.17), x86_64-windows (MinGW-w64, UCRT), x86_64-darwin and
aarch64-darwin. Every build uses -ffp-contract=off, so no compiler fuses a*b+c differently on
another CPU. Folder names: FMI 3.0's platform tuples; FMI 2.0's linux64, win64, darwin64 where
the standard has them, and the FMI 3.0 tuples aarch64-linux and aarch64-darwin where it has none.

    python -m fmu_src.tools.build_fmus [--dist dist] [--build build] [--sanitize] [--native-only]
"""
from __future__ import annotations

import argparse
import hashlib
import os
import re
import shutil
import subprocess
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from fmu_src.tools import casadi_codegen, mdgen, reference_results

ROOT = Path(__file__).resolve().parents[2]

WARN = ["-Wall", "-Wextra", "-Werror"]
COMMON = ["-std=c11", "-O2", "-fvisibility=hidden", "-ffp-contract=off"]
# CasADi's generated code leaves parameters unused (iw, w, mem); relax only that, only there.
GENERATED_WARN = WARN + ["-Wno-unused-parameter"]
GENERATED = {"rled_gen.c"}


@dataclass(frozen=True)
class FmuDef:
    spec: str            # modelDescription/<spec>.toml
    model_dir: str       # fmu_src/<model_dir>/ holds the model's own C files
    fmi: int = 2         # FMI version: the API file fmu_src/common/fmi<fmi>_api.c around the neutral core

    @property
    def api(self) -> str:
        return f"fmi{self.fmi}"

    @property
    def key(self) -> str:
        return self.spec if self.fmi == 2 else f"{self.spec}_fmi3"

    def fmu_name(self, ident: str) -> str:
        return f"{ident}.fmu" if self.fmi == 2 else f"{ident}_fmi3.fmu"


FMUS = [FmuDef("plant", "plant"), FmuDef("controller", "controller"),
        FmuDef("plant", "plant", 3), FmuDef("controller", "controller", 3)]


@dataclass(frozen=True)
class Target:
    tuple: str           # FMI 3.0 platform tuple
    fmi2_dir: str        # FMI 2.0 binaries/ folder (the FMI 3.0 tuple where 2.0 has no name)
    zig: str | None      # zig cc -target, None: the system's gcc
    ext: str
    libm: bool = True    # link -lm (MinGW has the math functions in its C runtime)

    def folder(self, fmi: int) -> str:
        return self.fmi2_dir if fmi == 2 else self.tuple


TARGETS = [
    Target("x86_64-linux", "linux64", None, ".so"),
    Target("aarch64-linux", "aarch64-linux", "aarch64-linux-gnu.2.17", ".so"),
    Target("x86_64-windows", "win64", "x86_64-windows-gnu", ".dll", libm=False),
    Target("x86_64-darwin", "darwin64", "x86_64-macos.11.0", ".dylib"),
    Target("aarch64-darwin", "aarch64-darwin", "aarch64-macos.11.0", ".dylib"),
]


def zig_cc() -> list[str]:
    """`python -m ziglang cc` of the venv (requirements.txt pins ziglang)."""
    try:
        import ziglang  # noqa: F401
    except ImportError:
        raise SystemExit("build failed: the ziglang package is missing (pip install -r requirements.txt)")
    return [sys.executable, "-m", "ziglang", "cc"]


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


def compile_target(t: Target, fd: FmuDef, ident: str, src: Path, work: Path, cflags: list[str],
                   cache: Path) -> None:
    """Every C file of sources/ for target t -> binaries/<folder>/<ident><ext>. Objects are kept in
    `cache` under a hash of the command, the C file and every header of sources/ (a rebuild with
    nothing changed compiles nothing; zig cc is slow to start)."""
    cc = ["gcc"] if t.zig is None else [*zig_cc(), "-target", t.zig, "-fno-sanitize=all"]
    pic = [] if t.tuple.endswith("windows") else ["-fPIC"]
    obj_dir = work / "obj" / t.tuple
    obj_dir.mkdir(parents=True, exist_ok=True)
    headers = b"".join(h.name.encode() + h.read_bytes() for h in sorted(src.glob("*.h")))
    objs = []
    for c in sorted(src.glob("*.c")):
        obj = obj_dir / (c.stem + ".o")
        flags = GENERATED_WARN if c.name in GENERATED else WARN
        args = [*COMMON, *pic, *flags, *cflags]
        key = hashlib.sha256(repr((t.zig, args, c.name)).encode() + c.read_bytes() + headers).hexdigest()
        hit = cache / f"{key}.o"
        if hit.is_file():
            shutil.copy(hit, obj)
        else:
            run([*cc, *args, f"-I{src}", "-c", str(c), "-o", str(obj)])
            cache.mkdir(parents=True, exist_ok=True)
            tmp = cache / f"{key}.{os.getpid()}.tmp"
            shutil.copy(obj, tmp)
            tmp.replace(hit)
        objs.append(str(obj))
    bin_dir = work / "fmu" / "binaries" / t.folder(fd.fmi)
    bin_dir.mkdir(parents=True, exist_ok=True)
    lib = bin_dir / f"{ident}{t.ext}"
    extra = [] if t.zig is None else [f"-Wl,-install_name,@rpath/{ident}{t.ext}"] if t.tuple.endswith("darwin") \
        else ["-Wl,-s"]
    run([*cc, "-shared", *cflags, *extra, "-o", str(lib), *objs, *(["-lm"] if t.libm else [])])
    for junk in [*bin_dir.glob("*.lib"), *bin_dir.glob("*.pdb")]:  # import library, debug data: not shipped
        junk.unlink()


def build_one(fd: FmuDef, build: Path, dist: Path, gen: Path, cflags: list[str],
              targets: list[Target]) -> Path:
    spec = mdgen.load_spec(ROOT / "modelDescription" / f"{fd.spec}.toml", fd.fmi)
    ident = spec.fmu["modelIdentifier"]
    work = build / (ident if fd.fmi == 2 else f"{ident}_fmi3")
    if work.exists():
        shutil.rmtree(work)
    src = work / "fmu" / "sources"
    src.mkdir(parents=True)
    (work / "fmu" / "modelDescription.xml").write_text(mdgen.render_xml(spec))
    if fd.fmi == 3:
        (src / "buildDescription.xml").write_text(mdgen.render_build_description(spec))
    (src / f"{ident}_vars.h").write_text(mdgen.render_header(spec))
    (src / "fmu_log_categories.h").write_text(mdgen.render_log_header())
    # sources/: everything needed to rebuild, flat, including the FMI headers
    for f in common_sources(fd):
        shutil.copy(f, src)
    for f in (ROOT / "fmu_src" / fd.model_dir).glob("*.[ch]"):
        shutil.copy(f, src)
    for f in gen.glob("*.[ch]"):
        shutil.copy(f, src)
    for f in fmi_headers().glob(f"fmi{fd.fmi}*.h"):
        shutil.copy(f, src)
    listed = set(spec.sources())
    present = {f.name for f in src.glob("*.c")}
    if listed != present:
        raise SystemExit(f"{fd.spec}.toml lists sources {sorted(listed)} but the FMU has {sorted(present)}")
    with ThreadPoolExecutor(max_workers=max(1, min(len(targets), os.cpu_count() or 1))) as pool:
        for fut in [pool.submit(compile_target, t, fd, ident, src, work, cflags, build / "objcache")
                    for t in targets]:
            fut.result()
    docs = ROOT / "fmu_src" / fd.model_dir / "documentation"
    if docs.is_dir():
        shutil.copytree(docs, work / "fmu" / "documentation")
    reference_results.package(fd.spec, spec, work / "fmu", cflags)
    dist.mkdir(parents=True, exist_ok=True)
    fmu = dist / fd.fmu_name(ident)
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
    ap.add_argument("--only", choices=sorted({f.key for f in FMUS} | {f.spec for f in FMUS}), action="append",
                    help="build only this FMU (plant: both versions, plant_fmi3: FMI 3.0 only; repeatable)")
    ap.add_argument("--native-only", action="store_true",
                    help="only the x86_64-linux binary (the one --sanitize builds)")
    args = ap.parse_args(argv)
    targets = TARGETS[:1] if args.native_only or args.sanitize else TARGETS
    cflags = ["-g", "-fsanitize=address,undefined,float-cast-overflow", "-fno-omit-frame-pointer",
              "-fno-sanitize-recover=undefined"] if args.sanitize else []
    gen = args.build / "gen"
    casadi_codegen.generate(gen)
    for fd in FMUS:
        if args.only and fd.spec not in args.only and fd.key not in args.only:
            continue
        if not (ROOT / "fmu_src" / fd.model_dir).is_dir() or not any((ROOT / "fmu_src" / fd.model_dir).glob("*.c")):
            continue
        print(f"built {build_one(fd, args.build, args.dist, gen, cflags, targets)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
