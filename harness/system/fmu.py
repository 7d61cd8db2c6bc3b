"""Load an FMI 2.0 co-simulation FMU with fmpy and talk to it by variable name.

fmpy does the work (unzip, read modelDescription.xml, load the binary, FMU2Slave); this module
adds the name -> value reference map, a logger that keeps every message the FMU sends, and
clear errors for a missing or unusable FMU file.
"""
from __future__ import annotations

import ctypes
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from functools import lru_cache
from typing import Any, Callable, Iterable, Sequence

from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
from fmpy.fmi2 import calloc as fmpy_calloc, free as fmpy_free

STATUS_NAMES = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}


class FmuFileError(ValueError):
    """The .fmu file is missing, not an FMU, or not the kind of FMU expected."""


@dataclass
class LogRecord:
    instance: str
    status: int
    category: str
    message: str

    def __str__(self) -> str:
        return f"[{self.instance}] {STATUS_NAMES.get(self.status, self.status)} {self.category}: {self.message}"


@dataclass
class Fmu:
    """One instance of a co-simulation FMU, addressed by variable names."""

    path: Path
    instance_name: str
    model_description: object
    slave: FMU2Slave
    vr: dict[str, int]
    unzip_dir: Path
    log: list[LogRecord] = field(default_factory=list)
    callbacks: Any = None            # the fmi2CallbackFunctions it was (or is to be) instantiated with
    keep_alive: list = field(default_factory=list)   # ctypes callbacks that must outlive the instance
    owns_unzip_dir: bool = True
    instantiated: bool = False

    @property
    def guid(self) -> str:
        return self.model_description.guid

    def vrs(self, names: Iterable[str]) -> list[int]:
        out = []
        for n in names:
            if n not in self.vr:
                raise KeyError(f"{self.path.name} has no variable {n!r}")
            out.append(self.vr[n])
        return out

    def get(self, names: Sequence[str]) -> list[float]:
        return list(self.slave.getReal(self.vrs(names)))

    def set(self, values: dict[str, float]) -> None:
        self.slave.setReal(self.vrs(values.keys()), [float(v) for v in values.values()])

    def variables(self, causality: str | None = None) -> list:
        return [v for v in self.model_description.modelVariables
                if causality is None or v.causality == causality]

    def start_values(self, causality: str = "parameter") -> dict[str, float]:
        return {v.name: float(v.start) for v in self.variables(causality) if v.start is not None}

    def messages(self, min_status: int = 0) -> list[str]:
        return [r.message for r in self.log if r.status >= min_status]

    def last_error(self) -> str:
        """The last message the FMU logged with status Discard or worse."""
        msgs = self.messages(2)
        return msgs[-1] if msgs else "no message from the FMU"

    def component_address(self) -> int:
        """The fmi2Component of this instance, as an integer address (for the C kernels)."""
        comp = self.slave.component
        return comp if isinstance(comp, int) else ctypes.cast(comp, ctypes.c_void_p).value

    def function_address(self, name: str) -> int:
        """The address of one FMI function of the loaded binary (fmi2DoStep, ...): the same C
        function fmpy calls, for the C kernels and for ctypes prototypes that skip fmpy's per-call
        argument checks. This wrapper is the only place that reads fmpy's function table."""
        return ctypes.cast(self.slave._functions[name], ctypes.c_void_p).value

    def save_state(self, state: ctypes.c_void_p) -> bool:
        """fmi2GetFMUstate into state (allocated on the first call, then overwritten): True if OK."""
        return self._state_call("fmi2GetFMUstate", ctypes.byref(state))

    def restore_state(self, state: ctypes.c_void_p) -> bool:
        return self._state_call("fmi2SetFMUstate", state)

    def free_state(self, state: ctypes.c_void_p) -> None:
        if state.value:
            self.slave.fmi2FreeFMUstate(self.slave.component, ctypes.byref(state))

    def _state_call(self, name: str, arg: Any) -> bool:
        try:
            return getattr(self.slave, name)(self.slave.component, arg) == 0
        except FMICallException:
            return False

    def free(self) -> None:
        try:
            if self.instantiated:
                self.slave.freeInstance()   # unloads the library too
            else:
                self.slave.freeLibrary()
        finally:
            if self.owns_unzip_dir:
                shutil.rmtree(self.unzip_dir, ignore_errors=True)


def check_fmu_file(path: Path) -> None:
    if not path.is_file():
        raise FmuFileError(f"{path}: no such FMU file (run ./build.sh first?)")
    if not zipfile.is_zipfile(path):
        raise FmuFileError(f"{path}: not an FMU (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            if "modelDescription.xml" not in z.namelist():
                raise FmuFileError(f"{path}: not an FMU (no modelDescription.xml)")
    except zipfile.BadZipFile as exc:
        raise FmuFileError(f"{path}: corrupt FMU archive ({exc})") from exc
    if bad is not None:
        raise FmuFileError(f"{path}: corrupt FMU archive (bad entry {bad})")


@lru_cache(maxsize=8)
def _checked_description(path: str, size: int, mtime_ns: int) -> Any:
    """check_fmu_file and the model description of one version of a file (a process loads the
    same FMU for every case: the archive's CRC check and the XML parse once, not each time)."""
    p = Path(path)
    check_fmu_file(p)
    try:
        md = read_model_description(path, validate=False)
    except Exception as exc:  # fmpy raises plain Exceptions for unreadable XML
        raise FmuFileError(f"{p}: unreadable modelDescription.xml ({exc})") from exc
    if md.fmiVersion != "2.0" or md.coSimulation is None:
        raise FmuFileError(f"{p}: not an FMI 2.0 co-simulation FMU")
    return md


def load(path: str | Path, instance_name: str, logging_on: bool = False,
         echo: Callable[[LogRecord], None] | None = None, *, unzip_dir: str | Path | None = None,
         guid: str | None = None, instantiate: bool = True) -> Fmu:
    """Extract, read, load and instantiate (the FMU is then in the 'instantiated' state).

    unzip_dir: an FMU already extracted there (instances on one directory share one loaded
    library; the directory is then the caller's, not removed by free()); guid: instantiate with
    another GUID than the model description's (a conformance test's wrong one); instantiate:
    False loads the binary only (fmi2Instantiate is then the caller's, with fmu.callbacks)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        check_fmu_file(path)  # raises the clear error
        raise
    md = _checked_description(str(path.resolve()), st.st_size, st.st_mtime_ns)
    owned = unzip_dir is None
    where = Path(extract(str(path))) if owned else Path(unzip_dir)

    def discard() -> None:
        if owned:
            shutil.rmtree(where, ignore_errors=True)

    try:
        slave = FMU2Slave(guid=guid or md.guid, unzipDirectory=str(where),
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
    except Exception as exc:
        discard()
        raise FmuFileError(f"{path}: cannot load the binary ({exc})") from exc
    fmu = Fmu(path=path, instance_name=instance_name, model_description=md, slave=slave,
              vr={v.name: v.valueReference for v in md.modelVariables}, unzip_dir=where, owns_unzip_dir=owned)

    def logger(env, name, status, category, message):  # noqa: ANN001 (ctypes callback)
        rec = LogRecord(instance=(name or b"").decode(errors="replace"), status=int(status),
                        category=(category or b"").decode(errors="replace"),
                        message=(message or b"").decode(errors="replace").replace("%%", "%"))
        fmu.log.append(rec)
        if echo is not None:
            echo(rec)

    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(logger)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy_calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy_free)
    fmu.callbacks = cb
    fmu.keep_alive = [logger]
    if not instantiate:
        return fmu
    try:
        slave.instantiate(callbacks=cb, loggingOn=logging_on)
    except Exception as exc:
        msgs = "; ".join(fmu.messages()) or "no message"
        slave.freeLibrary()
        discard()
        raise FmuFileError(f"{path}: fmi2Instantiate failed ({msgs})") from exc
    fmu.instantiated = True
    return fmu
