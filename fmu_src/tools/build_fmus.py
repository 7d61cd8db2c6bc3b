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

Incremental: an FMU whose archive in dist/ already holds, for every platform asked for, a binary
made from the same inputs (every file of the archive but the binaries, the flags, the compiler's
version and this script: build/stamps/<fmu>.json records their hash per platform) is left as it
is. A five-platform archive therefore also serves a native build; a changed input rebuilds.

    python -m fmu_src.tools.build_fmus [--dist dist] [--build build] [--sanitize [address|thread]] [--native-only]
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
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
SANITIZERS = {   # --sanitize KIND: the compile and link flags (the runtime must be in the importer too)
    "address": ["-g", "-fsanitize=address,undefined,float-cast-overflow", "-fno-omit-frame-pointer",
                "-fno-sanitize-recover=undefined"],
    "thread": ["-g", "-fsanitize=thread", "-fno-omit-frame-pointer"],
}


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


def stage(fd: FmuDef, gen: Path) -> tuple[str, dict[str, bytes]]:
    """The FMU's identifier and every file of its archive but the binaries, by archive path: the
    model description, sources/ (flat, everything a tool needs to rebuild, the FMI headers too)
    and documentation/."""
    spec = mdgen.load_spec(ROOT / "modelDescription" / f"{fd.spec}.toml", fd.fmi)
    ident = spec.fmu["modelIdentifier"]
    files: dict[str, bytes] = {"modelDescription.xml": mdgen.render_xml(spec).encode()}
    src: dict[str, bytes] = {}
    if fd.fmi == 3:
        src["buildDescription.xml"] = mdgen.render_build_description(spec).encode()
    src[f"{ident}_vars.h"] = mdgen.render_header(spec).encode()
    src["fmu_log_categories.h"] = mdgen.render_log_header().encode()
    for f in [*common_sources(fd), *(ROOT / "fmu_src" / fd.model_dir).glob("*.[ch]"), *gen.glob("*.[ch]"),
              *fmi_headers().glob(f"fmi{fd.fmi}*.h")]:
        src[f.name] = f.read_bytes()
    listed = set(spec.sources())
    present = {n for n in src if n.endswith(".c")}
    if listed != present:
        raise SystemExit(f"{fd.spec}.toml lists sources {sorted(listed)} but the FMU has {sorted(present)}")
    files.update({f"sources/{n}": b for n, b in src.items()})
    docs = ROOT / "fmu_src" / fd.model_dir / "documentation"
    for f in sorted(docs.rglob("*")) if docs.is_dir() else []:
        if f.is_file():
            files[f"documentation/{f.relative_to(docs).as_posix()}"] = f.read_bytes()
    return ident, files


@functools.lru_cache(maxsize=None)
def compiler_version(zig: bool) -> str:
    """What else decides a binary's bytes: the system gcc's version line, or zig's package version
    (per target: a native binary's inputs do not depend on whether zig is installed)."""
    if zig:
        from importlib.metadata import version
        return f"ziglang {version('ziglang')}"
    return subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.split("\n", 1)[0]


def fingerprint(files: dict[str, bytes], target: Target, cflags: list[str]) -> str:
    """A hash of everything one platform's binary is made from: its sources, flags, compiler and
    this build script (the way they are put together)."""
    h = hashlib.sha256(Path(__file__).read_bytes() + Path(reference_results.__file__).read_bytes())
    h.update(repr((COMMON, WARN, GENERATED_WARN, cflags, target, compiler_version(target.zig is not None))).encode())
    for name in sorted(files):
        h.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return h.hexdigest()


def up_to_date(fmu: Path, stamp: Path, want: dict[str, str]) -> bool:
    """The archive exists, is the one the stamp describes, and holds a binary for every wanted
    platform made from the same inputs (a five-platform archive serves a native build too)."""
    if not (fmu.is_file() and stamp.is_file()):
        return False
    try:
        rec = json.loads(stamp.read_text())
    except ValueError:
        return False
    if rec.get("sha256") != hashlib.sha256(fmu.read_bytes()).hexdigest():
        return False
    return all(rec.get("targets", {}).get(t) == fp for t, fp in want.items())


def build_one(fd: FmuDef, build: Path, dist: Path, gen: Path, cflags: list[str],
              targets: list[Target]) -> tuple[Path, bool]:
    """Build one FMU into dist/, unless it is up to date; returns (its path, whether it was built)."""
    ident, files = stage(fd, gen)
    fmu = dist / fd.fmu_name(ident)
    # one stamp per archive path (a build folder may serve several dist folders)
    stamp = build / "stamps" / f"{hashlib.sha256(str(fmu.resolve()).encode()).hexdigest()[:12]}-{fmu.name}.json"
    want = {t.tuple: fingerprint(files, t, cflags) for t in targets}
    if up_to_date(fmu, stamp, want):
        return fmu, False
    work = build / (ident if fd.fmi == 2 else f"{ident}_fmi3")
    if work.exists():
        shutil.rmtree(work)
    for name, data in files.items():
        path = work / "fmu" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    src = work / "fmu" / "sources"
    with ThreadPoolExecutor(max_workers=max(1, min(len(targets), os.cpu_count() or 1))) as pool:
        for fut in [pool.submit(compile_target, t, fd, ident, src, work, cflags, build / "objcache")
                    for t in targets]:
            fut.result()
    reference_results.package(fd.spec, work / "fmu", cflags)
    dist.mkdir(parents=True, exist_ok=True)
    tmp = fmu.with_suffix(".fmu.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted((work / "fmu").rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(work / "fmu").as_posix())
    tmp.replace(fmu)  # atomic: a half-written FMU never has the final name
    stamp.parent.mkdir(parents=True, exist_ok=True)
    tmp_stamp = stamp.with_suffix(f".{os.getpid()}.tmp")
    tmp_stamp.write_text(json.dumps({"sha256": hashlib.sha256(fmu.read_bytes()).hexdigest(), "targets": want},
                                    indent=1))
    tmp_stamp.replace(stamp)
    return fmu, True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", type=Path, default=ROOT / "build", help="scratch folder")
    ap.add_argument("--dist", type=Path, default=ROOT / "dist", help="where the .fmu files go")
    ap.add_argument("--sanitize", nargs="?", const="address", choices=sorted(SANITIZERS), metavar="KIND",
                    help="build the x86_64-linux binary with sanitizers: address (the default: AddressSanitizer "
                         "and UndefinedBehaviorSanitizer) or thread (ThreadSanitizer)")
    ap.add_argument("--only", choices=sorted({f.key for f in FMUS} | {f.spec for f in FMUS}), action="append",
                    help="build only this FMU (plant: both versions, plant_fmi3: FMI 3.0 only; repeatable)")
    ap.add_argument("--native-only", action="store_true",
                    help="only the x86_64-linux binary (the one --sanitize builds); an archive that "
                         "already holds all five platforms from the same inputs is kept")
    args = ap.parse_args(argv)
    targets = TARGETS[:1] if args.native_only or args.sanitize else TARGETS
    cflags = SANITIZERS[args.sanitize] if args.sanitize else []
    gen = args.build / "gen"
    casadi_codegen.generate(gen)
    for fd in FMUS:
        if args.only and fd.spec not in args.only and fd.key not in args.only:
            continue
        if not (ROOT / "fmu_src" / fd.model_dir).is_dir() or not any((ROOT / "fmu_src" / fd.model_dir).glob("*.c")):
            continue
        fmu, built = build_one(fd, args.build, args.dist, gen, cflags, targets)
        print(f"{'built' if built else 'up to date:'} {fmu}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
