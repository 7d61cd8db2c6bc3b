"""The one builder and loader of the harness's C kernels (fastloop.c, newton.c, and csvtext.c: the
results CSVs' text, see csvtext.py).

Each kernel is one C file compiled into a shared library under build/kernel/ with
``gcc -O2 -Wall -Wextra -Werror -ffp-contract=off`` (no fused multiply-add: the kernels' arithmetic
is the Python references' operation by operation, bitwise), next to a generated ``layout.h`` (the
recorded row's columns, from harness/system/layout.py). ``./build.sh`` builds them
(``python -m harness.coupling.kernels``); a library missing or older than its sources is
(re)built on first use, atomically (parallel workers may race). The kernels include the FMI 2.0
and FMI 3.0 headers (fmi2FunctionTypes.h, fmi3FunctionTypes.h) from fmpy's c-code folder
(harness.system.fmu.fmi_headers), on every compile command.
"""
from __future__ import annotations

import ctypes
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from harness.system import layout
from harness.system.fmu import fmi_headers
from harness.system.paths import KERNEL_BUILD

SRC_DIR = Path(__file__).resolve().parent
LAYOUT_SOURCE = Path(layout.__file__)
BUILDER = Path(__file__).resolve()   # its flags decide the library too
CFLAGS = ["-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-shared", "-fPIC"]
LDLIBS = ["-lm"]   # sqrt (its errno path)
KERNELS = {"fastloop": ("fastloop.c", "fastloop.h"), "newton": ("newton.c", "newton.h"),
           "csvtext": ("csvtext.c", "csvtext_tables.h")}
FMI_HEADERS = ("fmi2FunctionTypes.h", "fmi2TypesPlatform.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h")


class KernelError(RuntimeError):
    """The kernel cannot be built or loaded."""


def sources(name: str) -> list[Path]:
    return [SRC_DIR / f for f in KERNELS[name]] + [LAYOUT_SOURCE, BUILDER] + [fmi_headers() / h for h in FMI_HEADERS]


def default_library(name: str) -> Path:
    return KERNEL_BUILD / f"lib{name}.so"


def write_layout_header(folder: Path) -> Path:
    """folder/layout.h, rewritten only when its text changes."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "layout.h"
    text = layout.c_header()
    if not path.is_file() or path.read_text() != text:
        fd, tmp = tempfile.mkstemp(prefix=".layout.", suffix=".h", dir=folder)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


def compile_command(source: Path, out: Path, include: Path, cc: str | None = None,
                    extra: list[str] | None = None) -> list[str]:
    return [cc or os.environ.get("CC", "gcc"), *CFLAGS, *(extra or []), f"-I{include}", f"-I{fmi_headers()}",
            str(source), "-o", str(out), *LDLIBS]


def build(name: str, out: Path | None = None, cc: str | None = None, source: Path | None = None) -> Path:
    """Compile the kernel `name` (or another source: the bench's floors) into out, atomically."""
    out = Path(out or default_library(name))
    out.parent.mkdir(parents=True, exist_ok=True)
    include = write_layout_header(out.parent).parent
    fd, tmp = tempfile.mkstemp(prefix=f".lib{name}.", suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = compile_command(source or SRC_DIR / KERNELS[name][0], Path(tmp), include, cc)
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise KernelError(f"building the kernel failed: {' '.join(cmd)}\n{r.stderr.strip()}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def stale(lib: Path, srcs: list[Path]) -> bool:
    """The library is missing or older than one of its sources."""
    if not lib.is_file():
        return True
    m = lib.stat().st_mtime
    return any(s.stat().st_mtime > m for s in srcs)


_LOADED: dict[str, Any] = {}   # name -> the library loaded from its default path (one per process)


def load(name: str, path: Path | None = None, prototypes: dict[str, tuple[list, Any]] | None = None) -> Any:
    """The kernel's shared library (ctypes.CDLL), built first when it is missing or stale, with
    its functions' prototypes {name: (argtypes, restype)} set; loaded once per process from the
    default path."""
    if path is None and name in _LOADED:
        return _LOADED[name]
    lib_path = Path(path or os.environ.get(f"HARNESS_{name.upper()}_LIB", default_library(name)))
    if stale(lib_path, sources(name)):
        try:
            build(name, lib_path)
        except (OSError, KernelError) as exc:
            raise KernelError(f"the {name} kernel {lib_path} is missing and cannot be built: {exc} "
                              f"(run ./build.sh, or use --loop python)") from None
    lib = ctypes.CDLL(str(lib_path))
    for fn, (argtypes, restype) in (prototypes or {}).items():
        f = getattr(lib, fn)
        f.argtypes, f.restype = argtypes, restype
    if path is None:
        _LOADED[name] = lib
    return lib


def main(argv: list[str]) -> int:
    """python -m harness.coupling.kernels [--force] [NAME ...]: build the kernels (default: all)
    that are missing or older than their sources (--force: all of them)."""
    force = "--force" in argv
    names = [a for a in argv if a != "--force"] or list(KERNELS)
    for n in names:
        if n not in KERNELS:
            sys.stderr.write(f"usage: python -m harness.coupling.kernels [--force] [{' | '.join(KERNELS)} ...]\n")
            return 2
        lib = default_library(n)
        if not force and not stale(lib, sources(n)):
            print(f"{n} kernel: up to date: {lib}")
            continue
        try:
            print(f"{n} kernel: {build(n)}")
        except KernelError as exc:
            sys.stderr.write(f"{exc}\n")
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
