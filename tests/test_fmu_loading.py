"""harness.system.fmu's extraction: once per process and file version, shared by the instances,
removed when the process exits."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from harness.system import fmu as fmu_mod

ROOT = Path(__file__).resolve().parents[1]


def test_instances_share_one_extraction_and_run_independently(plant_path: Path) -> None:
    a = fmu_mod.load(plant_path, "a")
    b = fmu_mod.load(plant_path, "b")
    try:
        assert a.unzip_dir == b.unzip_dir == fmu_mod.extracted(plant_path)
        for f in (a, b):
            f.setup_experiment(0.0, None)
            f.enter_initialization_mode()
            f.exit_initialization_mode()
        vr = a.vrs(["u_P[1]", "q_dot[1]"])
        a.set_real(vr[:1], [50.0])
        a.do_step(0.0, 1e-3, True)
        b.do_step(0.0, 1e-3, True)
        # the same library, two instances: a's input does not reach b
        assert a.get_real(vr[1:])[0] != b.get_real(vr[1:])[0]
    finally:
        a.free()
        b.free()
    assert fmu_mod.extracted(plant_path).is_dir()   # free() removes nothing


def test_a_changed_file_is_extracted_again(plant_path: Path, tmp_path: Path) -> None:
    copy = tmp_path / "plant.fmu"
    shutil.copy(plant_path, copy)
    first = fmu_mod.extracted(copy)
    copy.write_bytes(plant_path.read_bytes() + b"")
    os.utime(copy, ns=(copy.stat().st_atime_ns, copy.stat().st_mtime_ns + 10**9))
    second = fmu_mod.extracted(copy)
    assert first != second and second.is_dir()


def test_the_extraction_is_removed_when_the_process_exits(plant_path: Path) -> None:
    code = ("import sys; from harness.system import fmu; "
            "f = fmu.load(sys.argv[1], 'p'); print(f.unzip_dir); f.free()")
    out = subprocess.run([sys.executable, "-c", code, str(plant_path)], cwd=ROOT, capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    where = Path(out.stdout.strip())
    assert where.name.startswith("harness-fmu-")
    assert not where.exists()


def test_a_forked_child_leaves_the_parents_extraction(plant_path: Path) -> None:
    """A child forked after the extraction that exits through its exit handlers (sys.exit) does
    not remove the parent's folder."""
    code = ("import os, sys; from harness.system import fmu; where = fmu.extracted(sys.argv[1]); pid = os.fork()\n"
            "if pid == 0: sys.exit(0)\n"
            "os.waitpid(pid, 0); print(where.is_dir())")
    out = subprocess.run([sys.executable, "-c", code, str(plant_path)], cwd=ROOT, capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "True"


def test_a_killed_process_extraction_is_swept_by_the_next_process(plant_path: Path) -> None:
    """A process killed after its extraction leaves its folder; the next process that extracts an
    FMU removes it (the folder's lock died with its process), and keeps the folder of a process
    still running (this one's, whose lock is held)."""
    code = ("import os, sys; from harness.system import fmu; print(fmu.extracted(sys.argv[1]), flush=True); "
            "os.kill(os.getpid(), 9)")
    out = subprocess.run([sys.executable, "-c", code, str(plant_path)], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    stale = Path(out.stdout.strip())
    assert out.returncode == -9 and stale.is_dir()
    mine = fmu_mod.extracted(plant_path)
    code = ("import sys; from harness.system import fmu; print(fmu.sweep_stale_extractions())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert int(out.stdout) >= 1
    assert not stale.exists()
    assert mine.is_dir()


def table(slave) -> dict:  # noqa: ANN001 (an fmpy slave)
    """The prototypes of a slave's FMI functions (fmpy's table, read as harness.system.fmu does)."""
    return {n: (f.argnames, f.argtypes, f.restype) for n, f in fmu_mod.function_table(slave).items()}


def test_later_instances_get_fmpys_own_function_prototypes(plant_path: Path, controller_path: Path) -> None:
    """The second and later slaves of a class take the prototypes the first one introspected:
    the same table (names, argument names and types, result type) as a plain fmpy slave, for
    both FMUs and both FMI versions; and the calls work."""
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
    fmi3 = {p: p.with_name(p.stem + "_fmi3.fmu") for p in (plant_path, controller_path)}
    for path in (plant_path, controller_path, fmi3[plant_path], fmi3[controller_path]):
        first, later = fmu_mod.load(path, "first"), fmu_mod.load(path, "later")
        md = fmu_mod.model_description(path)
        plain = (FMU3Slave if later.fmi == 3 else FMU2Slave)(
            guid=md.guid, unzipDirectory=str(later.unzip_dir), modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="plain")
        try:
            assert table(later.slave) == table(plain) == table(first.slave) and len(table(plain)) > 20
            # a later slave on the kept library has the attributes fmpy's own __init__ sets
            bare = fmu_mod.load(path, "bare", instantiate=False)
            mine, theirs = vars(bare.slave), vars(plain)
            bare.free()
            assert mine.keys() == theirs.keys()
            assert all(mine[k] == theirs[k] for k in ("guid", "modelIdentifier", "unzipDirectory", "fmiCallLogger",
                                                     "requireFunctions"))
            later.setup_experiment(0.0, None)
            later.enter_initialization_mode()
            later.exit_initialization_mode()
            later.do_step(0.0, 1e-6, True)
        finally:
            first.free()
            later.free()


def loaded(library: str) -> bool:
    """Whether the binary is loaded in this process (dlopen with RTLD_NOLOAD loads nothing; the
    reference it counts when the binary is there is given back)."""
    import ctypes
    libc = ctypes.CDLL(None)
    libc.dlopen.restype, libc.dlopen.argtypes = ctypes.c_void_p, [ctypes.c_char_p, ctypes.c_int]
    libc.dlclose.argtypes = [ctypes.c_void_p]
    handle = libc.dlopen(library.encode(), os.RTLD_NOLOAD | os.RTLD_LAZY)
    if not handle:
        return False
    libc.dlclose(handle)
    return True


def test_an_extractions_binary_stays_loaded_and_each_instance_starts_fresh(tmp_path: Path, plant_path: Path,
                                                                           plant3_path: Path) -> None:
    """After its instances are freed, the binary of the process's own extraction stays loaded and
    its FMI functions (with fmpy's prototypes) are the ones the next instance calls; that next
    instance is instantiated anew: what an earlier one was set to does not reach it. A binary in
    a caller's unzip_dir is unloaded with its last instance (fmpy's own behaviour)."""
    from fmpy import extract
    for path in (plant_path, plant3_path):
        copy = tmp_path / path.name       # a file of its own: a first load in this process
        shutil.copy(path, copy)
        first = fmu_mod.load(copy, "first")
        md = first.model_description
        lib = fmu_mod.library_file(str(first.unzip_dir), md.coSimulation.modelIdentifier, first.fmi == 3)
        vr = first.vrs(["R[1]"])
        start = float(next(v.start for v in first.variables() if v.name == "R[1]"))
        first.set_real(vr, [start * 3.0])
        first.setup_experiment(0.0, None)
        first.enter_initialization_mode()
        assert first.get_real(vr)[0] == start * 3.0
        functions = dict(fmu_mod.function_table(first.slave))
        first.free()
        assert loaded(lib)
        later = fmu_mod.load(copy, "later")
        try:
            table = fmu_mod.function_table(later.slave)
            assert table.keys() == functions.keys() and all(table[n] is functions[n] for n in table)
            later.setup_experiment(0.0, None)
            later.enter_initialization_mode()
            assert later.get_real(vr)[0] == start
            later.exit_initialization_mode()
            later.do_step(0.0, 1e-6, True)
        finally:
            later.free()
        own = Path(extract(str(copy), unzipdir=str(tmp_path / f"{path.stem}_own")))
        theirs = fmu_mod.load(copy, "theirs", unzip_dir=own)
        lib = fmu_mod.library_file(str(own), md.coSimulation.modelIdentifier, theirs.fmi == 3)
        assert loaded(lib)
        theirs.free()
        assert not loaded(lib)


def test_loading_from_threads_at_once_leaves_the_working_directory(plant_path: Path, controller_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """fmpy loads a binary with os.chdir to its folder, dlopen, and os.chdir back: the working
    directory is the process's, so two threads loading at once (a Dask worker with several
    threads) could leave it in an FMU's folder. The wrapper loads one binary at a time. Each
    dlopen here is made to take 20 ms (a large library on a slow disk), so that threads that
    were not serialised would interleave inside that window."""
    import fmpy.fmi1
    import threading
    import time
    real = fmpy.fmi1.cdll

    class SlowLoader:
        def LoadLibrary(self, path: str):  # noqa: ANN201, N802 (ctypes' name)
            time.sleep(0.02)
            return real.LoadLibrary(path)

    monkeypatch.setattr(fmpy.fmi1, "cdll", SlowLoader())
    cwd = os.getcwd()
    paths = [plant_path, controller_path] * 4
    start = threading.Barrier(len(paths))

    def one(p: Path) -> None:
        start.wait()
        fmu_mod.load(p, "threaded").free()

    threads = [threading.Thread(target=one, args=(p,)) for p in paths]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert os.getcwd() == cwd
