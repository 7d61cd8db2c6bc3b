"""The binaries of the five platforms in every FMU, and proof that they run where we cannot log in.

- Structure (every binary, both FMI versions, read with lief): the five platform folders, each
  library of its platform's format and architecture, exporting exactly the functions its FMI
  version requires (tests/fmi_exports.py, read from the FMI headers) and importing only the C
  runtime and libm. The macOS binaries are checked only this way: they are built, not run.
- Runs: tests/c/closed_loop.c, an importer of ours, compiled for x86_64-linux (gcc), x86_64-windows
  and aarch64-linux (zig cc), runs a short closed loop of both FMUs of one FMI version; the Windows
  one under Wine, the aarch64 one under qemu-user. Each trajectory must match the native run within
  1e-12 of each signal's largest magnitude (the Windows C runtime's sin/cos are not glibc's: the
  runs differ by a few ulp, see README); the native FMI 2.0 and 3.0 runs are bitwise equal.

Wine, qemu-user and the aarch64 C library are Debian packages (.ci/run installs them): without
them these tests fail on CI (CI set) and are skipped elsewhere, saying what to install. Likewise
the archives of `./build.sh` hold the native binary only; `./build.sh dist` (which .ci/run runs
first) adds the other four platforms.
"""
from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from fmi_exports import fmi_header, required_functions

ROOT = Path(__file__).resolve().parents[1]
IMPORTER = ROOT / "tests" / "c" / "closed_loop.c"
IDENTS = ("rled_plant", "oya_controller")
# (FMI 3.0 tuple, FMI 2.0 folder, extension, lief format, architecture)
PLATFORMS = [
    ("x86_64-linux", "linux64", ".so", "ELF", "X86_64"),
    ("aarch64-linux", "aarch64-linux", ".so", "ELF", "AARCH64"),
    ("x86_64-windows", "win64", ".dll", "PE", "AMD64"),
    ("x86_64-darwin", "darwin64", ".dylib", "MACHO", "X86_64"),
    ("aarch64-darwin", "aarch64-darwin", ".dylib", "MACHO", "ARM64"),
]
# the loop: 5000 steps of 4 us (beta = 2: h_lim = 9.8 us), a row every 100 steps
STEPS, H, EVERY = 5000, 4e-6, 100
REL_TOL = 1e-12
APT = "apt-get install -y wine64 qemu-user libc6-arm64-cross"


def fmu_file(ident: str, fmi: int) -> Path:
    p = ROOT / "dist" / (f"{ident}.fmu" if fmi == 2 else f"{ident}_fmi3.fmu")
    if not p.is_file():
        pytest.fail(f"{p} is missing: run ./build.sh first")
    return p


def missing_tool(what: str) -> None:
    missing(f"{what} is not installed (Debian: {APT})")


def missing(msg: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


def all_platforms(path: Path, fmi: int) -> Path:
    """The archive, once it is known to hold a binary for each of the five platforms."""
    with zipfile.ZipFile(path) as z:
        folders = {n.split("/")[1] for n in z.namelist() if n.startswith("binaries/") and n.count("/") == 2}
    if len(folders) == 1 and folders == {"x86_64-linux" if fmi == 3 else "linux64"}:
        missing(f"{path.name} holds the native binary only: ./build.sh dist builds all five platforms")
    return path


# ================================================================ structure, with lief


def lief_binary(data: bytes):  # noqa: ANN201
    import lief
    lief.logging.disable()
    b = lief.parse(list(data))
    assert b is not None, "lief cannot read it"
    return b


def exports_and_imports(b) -> tuple[set[str], set[str], str, str]:  # noqa: ANN001
    import lief
    if isinstance(b, lief.ELF.Binary):
        exports = {s.name for s in b.dynamic_symbols if s.exported}
        return exports, set(b.libraries), "ELF", b.header.machine_type.name
    if isinstance(b, lief.PE.Binary):
        exports = {e.name for e in b.get_export().entries} if b.has_exports else set()
        return exports, {i.name for i in b.imports}, "PE", b.header.machine.name
    assert isinstance(b, lief.MachO.Binary)
    assert b.header.file_type == lief.MachO.Header.FILE_TYPE.DYLIB
    # the two symbols every dylib's linker defines are not ours
    exports = {s.name[1:] for s in b.exported_symbols if s.name not in ("__mh_dylib_header", "___dso_handle")}
    own = b.get(lief.MachO.LoadCommand.TYPE.ID_DYLIB).name
    libs = {lib.name for lib in b.libraries if lib.name != own}
    return exports, libs, "MACHO", b.header.cpu_type.name


def allowed_import(fmt: str, lib: str) -> bool:
    if fmt == "ELF":
        return lib in ("libc.so.6", "libm.so.6")
    if fmt == "PE":  # the Universal C Runtime and the kernel
        return lib.lower() == "kernel32.dll" or lib.lower().startswith("api-ms-win-crt-")
    return lib == "/usr/lib/libSystem.B.dylib"  # macOS: libc and libm are libSystem


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("ident", IDENTS)
def test_every_platform_binary_exports_the_fmi_api_only(ident: str, fmi: int) -> None:
    required = required_functions(fmi)
    with zipfile.ZipFile(all_platforms(fmu_file(ident, fmi), fmi)) as z:
        binaries = sorted(n for n in z.namelist() if n.startswith("binaries/") and not n.endswith("/"))
        expected = sorted(f"binaries/{t3 if fmi == 3 else t2}/{ident}{ext}" for t3, t2, ext, _, _ in PLATFORMS)
        assert binaries == expected
        for (t3, t2, ext, fmt, arch), name in zip(sorted(PLATFORMS, key=lambda p: f"{p[0] if fmi == 3 else p[1]}"),
                                                 binaries):
            assert name == f"binaries/{t3 if fmi == 3 else t2}/{ident}{ext}"
            exports, imports, got_fmt, got_arch = exports_and_imports(lief_binary(z.read(name)))
            assert (got_fmt, got_arch) == (fmt, arch), name
            assert exports == required, f"{name}: extra {sorted(exports - required)}, missing {sorted(required - exports)}"
            assert imports and all(allowed_import(fmt, lib) for lib in imports), f"{name}: imports {sorted(imports)}"


def test_export_check_sees_a_stray_symbol(tmp_path: Path) -> None:
    """Negative control: a library exporting one function too many is seen as such."""
    c = tmp_path / "x.c"
    c.write_text("int fmi2DoStep(void) { return 0; }\nint helper(void) { return 1; }\n")
    so = tmp_path / "x.so"
    subprocess.run(["gcc", "-shared", "-fPIC", str(c), "-o", str(so)], check=True)
    exports, _, _, _ = exports_and_imports(lief_binary(so.read_bytes()))
    assert "helper" in exports and exports != required_functions(2)


# ================================================================ runs under emulation


def zig_cc() -> list[str]:
    try:
        import ziglang  # noqa: F401
    except ImportError:
        pytest.fail("the ziglang package is missing: pip install -r requirements.txt")
    return [sys.executable, "-m", "ziglang", "cc"]


@pytest.fixture(scope="session")
def loop_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The four FMUs unzipped, and the importer compiled for the three targets."""
    d = tmp_path_factory.mktemp("closed_loop")
    for ident in IDENTS:
        for fmi in (2, 3):
            with zipfile.ZipFile(fmu_file(ident, fmi)) as z:
                z.extractall(d / f"{ident}_fmi{fmi}")
    inc = f"-I{fmi_header('fmi3Functions.h').parent}"
    flags = ["-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", inc, str(IMPORTER)]
    builds = {
        "x86_64-linux": ["gcc", *flags, "-o", str(d / "loop_x86_64"), "-ldl"],
        "aarch64-linux": [*zig_cc(), "-target", "aarch64-linux-gnu.2.17", *flags, "-o", str(d / "loop_aarch64"), "-ldl"],
        "x86_64-windows": [*zig_cc(), "-target", "x86_64-windows-gnu", *flags, "-o", str(d / "loop.exe")],
    }
    for target, cmd in builds.items():
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, f"the importer does not compile for {target}:\n{res.stderr}"
    return d


def vrs() -> list[str]:
    """The 16 value references closed_loop.c takes, from the FMI 2.0 XML (the same in 3.0)."""
    from fmpy import read_model_description
    out = []
    for ident, names in (("rled_plant", ["u_P", "q", "I_P"]), ("oya_controller", ["q", "I_P", "q_d", "q_d_dot", "u_P"])):
        md = read_model_description(str(fmu_file(ident, 2)))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        md3 = read_model_description(str(fmu_file(ident, 3)))
        assert all(vr[v.name] == v.valueReference for v in md3.modelVariables if v.name in vr)
        out += [str(vr[f"{n}[{i}]"]) for n in names for i in (1, 2)]
    return out


def tokens() -> tuple[str, str]:
    from fmpy import read_model_description
    return tuple(read_model_description(str(fmu_file(i, 2))).guid for i in IDENTS)  # type: ignore[return-value]


def run_loop(d: Path, target: str, fmi: int) -> list[list[float]]:
    t3, t2, ext = {p[0]: p[:3] for p in PLATFORMS}[target]
    folder = t3 if fmi == 3 else t2
    libs = [d / f"{ident}_fmi{fmi}" / "binaries" / folder / f"{ident}{ext}" for ident in IDENTS]
    env = dict(os.environ)
    if target == "x86_64-linux":
        cmd = [str(d / "loop_x86_64")]
    elif target == "aarch64-linux":
        if shutil.which("qemu-aarch64") is None:
            missing_tool("qemu-user (qemu-aarch64)")
        if not Path("/usr/aarch64-linux-gnu/lib/libc.so.6").is_file():
            missing_tool("the aarch64 C library (/usr/aarch64-linux-gnu)")
        cmd = ["qemu-aarch64", "-L", "/usr/aarch64-linux-gnu", str(d / "loop_aarch64")]
    else:
        # Debian's wine64 package puts its loader in /usr/lib/wine (/usr/bin/wine comes with "wine")
        wine = shutil.which("wine") or shutil.which("wine64") or shutil.which("wine64", path="/usr/lib/wine")
        if wine is None:
            missing_tool("wine64")
        env |= {"WINEPREFIX": str(d / "wineprefix"), "WINEDEBUG": "-all"}
        cmd = [wine, str(d / "loop.exe")]
        libs = ["Z:" + str(p).replace("/", "\\") for p in libs]  # Wine maps / to drive Z:
    pt, ct = tokens()
    args = [str(fmi), str(libs[0]), pt, str(libs[1]), ct, str(STEPS), repr(H), str(EVERY), *vrs()]
    res = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, f"{target} FMI {fmi}: exit {res.returncode}\n{res.stderr[-3000:]}"
    rows = [[struct.unpack(">d", bytes.fromhex(x))[0] for x in line.split()] for line in res.stdout.split("\n") if line]
    assert len(rows) == STEPS // EVERY + 1, res.stdout[-500:]
    return rows


@pytest.fixture(scope="session")
def native(loop_dir: Path) -> dict[int, list[list[float]]]:
    return {fmi: run_loop(loop_dir, "x86_64-linux", fmi) for fmi in (2, 3)}


def test_native_loop_fmi2_and_fmi3_are_bitwise_equal(native: dict[int, list[list[float]]]) -> None:
    assert native[2] == native[3]
    assert native[2][0] != native[2][-1]  # the arm moved
    assert abs(native[2][-1][0] - STEPS * H) < 1e-15


def deviation(a: list[list[float]], b: list[list[float]]) -> float:
    """The largest difference of a signal, relative to that signal's largest magnitude."""
    worst = 0.0
    for j in range(len(a[0])):
        scale = max(abs(r[j]) for r in a)
        worst = max(worst, max(abs(r[j] - s[j]) for r, s in zip(a, b)) / scale)
    return worst


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("target", ["aarch64-linux", "x86_64-windows"])
def test_emulated_loop_matches_the_native_run(loop_dir: Path, native: dict[int, list[list[float]]],
                                              target: str, fmi: int) -> None:
    all_platforms(fmu_file(IDENTS[0], fmi), fmi)
    all_platforms(fmu_file(IDENTS[1], fmi), fmi)
    rows = run_loop(loop_dir, target, fmi)
    assert [r[0] for r in rows] == [r[0] for r in native[fmi]]  # the same communication points
    dev = deviation(native[fmi], rows)
    assert dev <= REL_TOL, f"{target} FMI {fmi}: deviates by {dev:.3g} of the signals' magnitudes"


def test_deviation_sees_a_difference() -> None:
    """Negative control for the comparison: a change of 1e-11 of a signal's size is caught."""
    a = [[0.0, 1.0, -2.0], [1.0, 2.0, 3.0]]
    b = [[0.0, 1.0, -2.0], [1.0, 2.0 + 3e-11, 3.0]]
    assert deviation(a, b) > REL_TOL and deviation(a, a) == 0.0
