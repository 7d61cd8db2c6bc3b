"""Load an FMI 2.0 or FMI 3.0 co-simulation FMU with fmpy and talk to it by variable name.

fmpy does the work (read modelDescription.xml, load the binary, FMU2Slave / FMU3Slave); this
module adds the extraction of each FMU file once per process (``extracted``), its binary kept
loaded and its FMI functions looked up once for all its instances (``_LIBRARIES``), the name ->
value reference map, a logger that keeps every message the FMU
sends, clear errors for a missing or unusable FMU file, and version-neutral methods for every
call the harness makes (``Fmu.fmi`` is 2 or 3): initialisation, stepping, Float64 ("Real")
access by value reference, FMU states and input derivatives. Nothing outside this module calls
fmpy's slave objects. ``FMI_FUNCTIONS`` is the one table that maps a call's role ("get", "set",
"step", ...) to its FMI 2.0 and FMI 3.0 function names (for the C kernels' function pointers and
for messages).

What differs between the versions and is handled here:

- FMI 3.0 has no fmi3SetupExperiment: ``setup_experiment`` keeps the start and stop time and
  ``enter_initialization_mode`` passes them to fmi3EnterInitializationMode.
- The logger: FMI 2.0's gets the instance name and printf-style text (our FMUs escape ``%``),
  FMI 3.0's only the finished text (the instance is this one).
- fmi3DoStep's out-arguments: a step that returns early or asks to terminate has not reached
  t + h; ``do_step`` (and the C kernels) treat it as FMI 2.0's Discard (status 2), a failed step.
- Input derivatives: FMI 3.0 co-simulation has none. Our FMI 3.0 controller has an input
  ``der_<k>_<name>`` for the k-th derivative of the input ``<name>`` (docs/fmi.md, "FMI 3.0");
  ``set_input_derivatives`` sets those inputs (fmi3SetFloat64), bitwise the same step as
  fmi2SetRealInputDerivatives. The XML has no standard attribute for "the k-th derivative of an
  input", so the link is that naming convention, checked against the model description (an
  input of that name must exist and be a Float64 input).
"""
from __future__ import annotations

import atexit
import ctypes
import os
import re
import shutil
import stat
import tempfile
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from functools import lru_cache
from typing import Any, Callable, Iterable, Sequence

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
from fmpy.fmi2 import calloc as fmpy_calloc, free as fmpy_free
from fmpy.fmi3 import FMU3Slave, fmi3LogMessageCallback

STATUS_NAMES = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
VERSIONS = {"2.0": 2, "3.0": 3}
DISCARD = 2   # the status of a step that did not reach t + h (fmi2Discard; FMI 3.0: earlyReturn, terminate)

# role -> (FMI 2.0 function, FMI 3.0 function); None: the version has no such function
FMI_FUNCTIONS: dict[str, tuple[str, str | None]] = {
    "instantiate": ("fmi2Instantiate", "fmi3InstantiateCoSimulation"),
    "setup_experiment": ("fmi2SetupExperiment", "fmi3EnterInitializationMode"),   # 3.0: its start/stop time
    "enter_initialization": ("fmi2EnterInitializationMode", "fmi3EnterInitializationMode"),
    "exit_initialization": ("fmi2ExitInitializationMode", "fmi3ExitInitializationMode"),
    "get": ("fmi2GetReal", "fmi3GetFloat64"),
    "set": ("fmi2SetReal", "fmi3SetFloat64"),
    "step": ("fmi2DoStep", "fmi3DoStep"),
    "terminate": ("fmi2Terminate", "fmi3Terminate"),
    "get_state": ("fmi2GetFMUstate", "fmi3GetFMUState"),
    "set_state": ("fmi2SetFMUstate", "fmi3SetFMUState"),
    "free_state": ("fmi2FreeFMUstate", "fmi3FreeFMUState"),
    "set_input_derivatives": ("fmi2SetRealInputDerivatives", None),   # 3.0: fmi3SetFloat64 on der inputs
}
REAL_TYPES = ("Real", "Float64")   # a double-valued variable's type in FMI 2.0 / FMI 3.0

# ctypes prototypes of the binary's own functions, taking plain integer addresses (no per-call
# pointer type checks: about 15 % of the Python loop's time)
GETSET = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
DOSTEP = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
GETSET3 = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p,
                           ctypes.c_size_t)
DOSTEP3 = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool,
                           ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)

DER_NAME = re.compile(r"der_([1-9][0-9]*)_(.+)")   # FMI 3.0: der_<order>_<input>


def fmi_headers() -> Path:
    """The folder of the FMI 2.0 and 3.0 C headers (fmpy ships both; the C kernels include them)."""
    import fmpy
    return Path(fmpy.__file__).parent / "c-code"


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
    """One instance of a co-simulation FMU (FMI 2.0 or 3.0), addressed by variable names."""

    path: Path
    instance_name: str
    model_description: object
    slave: FMU2Slave | FMU3Slave
    vr: dict[str, int]
    unzip_dir: Path
    log: list[LogRecord] = field(default_factory=list)
    callbacks: Any = None            # FMI 2.0: the fmi2CallbackFunctions it was (or is to be) instantiated
    #                                  with; FMI 3.0: its fmi3LogMessageCallback
    keep_alive: list = field(default_factory=list)   # ctypes callbacks that must outlive the instance
    instantiated: bool = False
    fmi: int = 2                     # the FMI major version: 2 or 3
    start_time: float = 0.0          # FMI 3.0: setup_experiment's times, for enter_initialization_mode
    stop_time: float | None = None
    logger: Callable[..., None] | None = None   # the Python logger (FMI 3.0: what FMU3Slave wraps)
    der_vrs: dict[tuple[tuple[str, ...], tuple[int, ...]], list[int]] = field(default_factory=dict)

    @property
    def guid(self) -> str:
        return self.model_description.guid

    @property
    def fmi_version(self) -> str:
        return self.model_description.fmiVersion

    def vrs(self, names: Iterable[str]) -> list[int]:
        out = []
        for n in names:
            if n not in self.vr:
                raise KeyError(f"{self.path.name} has no variable {n!r}")
            out.append(self.vr[n])
        return out

    # -- the FMI calls, version-neutral (each raises fmpy's FMICallException on a status > Warning)
    def function_name(self, role: str) -> str:
        """The FMI function of this FMU's version that does `role` (FMI_FUNCTIONS)."""
        name = FMI_FUNCTIONS[role][self.fmi - 2]
        if name is None:
            raise KeyError(f"FMI {self.fmi}.0 has no function for {role!r}")
        return name

    def instantiate(self, logging_on: bool = False, **options: Any) -> None:
        """fmi2Instantiate (with self.callbacks) or fmi3InstantiateCoSimulation (options: FMU3Slave's,
        e.g. eventModeUsed)."""
        if self.fmi == 3:
            self.slave.instantiate(loggingOn=logging_on, logMessage=self.logger, **options)
        else:
            self.slave.instantiate(callbacks=self.callbacks, loggingOn=logging_on, **options)
        self.instantiated = True

    def setup_experiment(self, start_time: float = 0.0, stop_time: float | None = None) -> None:
        """fmi2SetupExperiment; FMI 3.0: the times are kept for enter_initialization_mode."""
        self.start_time, self.stop_time = start_time, stop_time
        if self.fmi == 2:
            self.slave.setupExperiment(startTime=start_time, stopTime=stop_time)

    def enter_initialization_mode(self) -> None:
        if self.fmi == 3:
            self.slave.enterInitializationMode(startTime=self.start_time, stopTime=self.stop_time)
        else:
            self.slave.enterInitializationMode()

    def exit_initialization_mode(self) -> None:
        self.slave.exitInitializationMode()

    def terminate(self) -> None:
        self.slave.terminate()

    def reset(self) -> None:
        self.slave.reset()

    def set_debug_logging(self, on: bool, categories: Sequence[str]) -> None:
        self.slave.setDebugLogging(on, list(categories))

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        """fmi2GetReal / fmi3GetFloat64 of scalar variables."""
        if self.fmi == 3:
            return list(self.slave.getFloat64(list(vrs)))
        return list(self.slave.getReal(vrs))

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """fmi2SetReal / fmi3SetFloat64 of scalar variables."""
        if self.fmi == 3:
            self.slave.setFloat64(list(vrs), [float(v) for v in values])
        else:
            self.slave.setReal(vrs, values)

    def do_step(self, t: float, h: float, no_set_prior_state: bool = True) -> None:
        """fmi2DoStep / fmi3DoStep; an FMI 3.0 step that returns early or asks to terminate did not
        reach t + h and raises as a Discard."""
        if self.fmi == 3:
            _, terminate, early, _ = self.slave.doStep(t, h, no_set_prior_state)
            if terminate or early:
                raise FMICallException(function="fmi3DoStep", status=DISCARD)
        else:
            self.slave.doStep(t, h, no_set_prior_state)

    def get(self, names: Sequence[str]) -> list[float]:
        return self.get_real(self.vrs(names))

    def set(self, values: dict[str, float]) -> None:
        self.set_real(self.vrs(values.keys()), [float(v) for v in values.values()])

    # -- input derivatives
    def derivative_inputs(self) -> dict[tuple[str, int], str]:
        """FMI 3.0: {(input, order): the input carrying that derivative} (der_<order>_<input>);
        empty for FMI 2.0, whose derivatives go through fmi2SetRealInputDerivatives."""
        if self.fmi != 3:
            return {}
        inputs = {v.name: v for v in self.variables("input") if v.type in REAL_TYPES}
        out = {}
        for name in inputs:
            m = DER_NAME.fullmatch(name)
            if m and m.group(2) in inputs:
                out[(m.group(2), int(m.group(1)))] = name
        return out

    def input_derivative_vrs(self, names: Sequence[str], orders: Sequence[int]) -> list[int]:
        """The value references that set_input_derivatives(names, orders, ...) writes: FMI 2.0 the
        inputs' own (with the orders: fmi2SetRealInputDerivatives), FMI 3.0 the derivative inputs'
        (fmi3SetFloat64). KeyError naming the missing input when the FMU has none."""
        key = (tuple(names), tuple(int(k) for k in orders))
        got = self.der_vrs.get(key)
        if got is not None:
            return got
        if len(key[0]) != len(key[1]):
            raise ValueError(f"{len(key[0])} names but {len(key[1])} orders")
        if self.fmi == 2:
            got = self.vrs(key[0])
        else:
            ders = self.derivative_inputs()
            missing = [f"der_{k}_{n}" for n, k in zip(*key) if (n, k) not in ders]
            if missing:
                raise KeyError(f"{self.path.name} (FMI 3.0) has no input {missing[0]} carrying the derivative of "
                               f"order {missing[0].split('_')[1]} of an input (FMI 3.0 has no input derivatives)")
            got = self.vrs(ders[(n, k)] for n, k in zip(*key))
        self.der_vrs[key] = got
        return got

    def set_input_derivatives(self, names: Sequence[str], orders: Sequence[int], values: Sequence[float]) -> None:
        """The orders-th derivatives of the inputs `names` over the next step: FMI 2.0
        fmi2SetRealInputDerivatives, FMI 3.0 fmi3SetFloat64 on the derivative inputs."""
        vrs = self.input_derivative_vrs(names, orders)
        if self.fmi == 3:
            self.slave.setFloat64(vrs, [float(v) for v in values])
        else:
            self.slave.setRealInputDerivatives(vrs, list(orders), list(values))

    # -- the model description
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

    # -- the binary's own functions (the C kernels, the Python loops' ctypes prototypes)
    def component_address(self) -> int:
        """The fmi2Component / fmi3Instance of this instance, as an integer address (for the C kernels)."""
        comp = self.slave.component
        return comp if isinstance(comp, int) else ctypes.cast(comp, ctypes.c_void_p).value

    def function_address(self, role: str) -> int:
        """The address of the FMI function of the loaded binary that does `role` ("get", "set",
        "step", "get_state", "set_state", "free_state", "set_input_derivatives": FMI_FUNCTIONS):
        the same C function fmpy calls, for the C kernels and for ctypes prototypes that skip
        fmpy's per-call argument checks. This wrapper is the only place that reads fmpy's
        function table."""
        return ctypes.cast(function_table(self.slave)[self.function_name(role)], ctypes.c_void_p).value

    def raw_calls(self) -> tuple[Callable, Callable, Callable]:
        """get(c, vr, n, values), set(c, vr, n, values), step(c, t, h, no_set_prior) on integer
        addresses, FMI 2.0's signatures whatever the version: the binary's own functions (FMI 3.0:
        behind a thin adapter passing nValues = n and the DoStep out-arguments; a step returning
        early or asking to terminate returns DISCARD)."""
        get, put, step = (self.function_address(r) for r in ("get", "set", "step"))
        if self.fmi == 2:
            return GETSET(get), GETSET(put), DOSTEP(step)
        get3, set3, step3 = GETSET3(get), GETSET3(put), DOSTEP3(step)
        flags = (ctypes.c_bool * 3)()
        last = ctypes.c_double()
        a_flags = [ctypes.addressof(flags) + i * ctypes.sizeof(ctypes.c_bool) for i in range(3)]
        a_last = ctypes.addressof(last)

        def get_real(c: int, vr: int, n: int, values: int) -> int:
            return get3(c, vr, n, values, n)

        def set_real(c: int, vr: int, n: int, values: int) -> int:
            return set3(c, vr, n, values, n)

        def do_step(c: int, t: float, h: float, no_set_prior: int) -> int:
            _ = last
            st = step3(c, t, h, bool(no_set_prior), *a_flags, a_last)
            return DISCARD if st <= 1 and (flags[1] or flags[2]) else st

        return get_real, set_real, do_step

    # -- FMU states: new ones, raising on failure (get_fmu_state ...), or one reused buffer that
    # fmi2GetFMUstate / fmi3GetFMUState overwrites in place, with a status (save_state ...: masters)
    def get_fmu_state(self) -> Any:
        """A new FMU state of the instance (free it with free_fmu_state)."""
        return self.slave.getFMUState() if self.fmi == 3 else self.slave.getFMUstate()

    def set_fmu_state(self, state: Any) -> None:
        if self.fmi == 3:
            self.slave.setFMUState(state)
        else:
            self.slave.setFMUstate(state)

    def free_fmu_state(self, state: Any) -> None:
        if self.fmi == 3:
            self.slave.freeFMUState(state)
        else:
            self.slave.freeFMUstate(state)

    def serialize_fmu_state(self, state: Any) -> bytes:
        return bytes(self.slave.serializeFMUState(state) if self.fmi == 3 else self.slave.serializeFMUstate(state))

    def deserialize_fmu_state(self, data: bytes, state: Any = None) -> Any:
        """The serialised state data as an FMU state (into state when given, else a new one)."""
        if self.fmi == 3:
            return self.slave.deserializeFMUState(data, state)
        return self.slave.deSerializeFMUstate(data, state)

    def save_state(self, state: ctypes.c_void_p) -> bool:
        """fmi2GetFMUstate / fmi3GetFMUState into state (allocated on the first call, then
        overwritten): True if OK."""
        return self._state_call("get_state", ctypes.byref(state))

    def restore_state(self, state: ctypes.c_void_p) -> bool:
        return self._state_call("set_state", state)

    def free_state(self, state: ctypes.c_void_p) -> None:
        if state.value:
            getattr(self.slave, self.function_name("free_state"))(self.slave.component, ctypes.byref(state))

    def _state_call(self, role: str, arg: Any) -> bool:
        try:
            return getattr(self.slave, self.function_name(role))(self.slave.component, arg) == 0
        except FMICallException:
            return False

    def free(self) -> None:
        if self.instantiated:
            self.slave.freeInstance()   # unloads the library too
        else:
            self.slave.freeLibrary()


MAX_UNPACKED_BYTES = 200 * 1024 * 1024   # an FMU's default limit: ours unpack to 0.25 MB (all platforms: 1 MB)
MAX_BYTES_ENV = "HARNESS_FMU_MAX_BYTES"
DRIVE = re.compile(r"^[A-Za-z]:")


def max_unpacked_bytes() -> int:
    """The largest total uncompressed size of an FMU archive the harness opens: $HARNESS_FMU_MAX_BYTES
    (bytes), else MAX_UNPACKED_BYTES."""
    text = os.environ.get(MAX_BYTES_ENV, "").strip()
    if not text:
        return MAX_UNPACKED_BYTES
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise FmuFileError(f"${MAX_BYTES_ENV} = {text!r}: expected a positive number of bytes")
    return v


def check_archive(z: zipfile.ZipFile, name: str) -> None:
    """Refuse (FmuFileError, one line) an archive that would be harmful to extract or to read,
    from its directory alone: a total uncompressed size above max_unpacked_bytes() (zipfile
    never writes more than an entry's declared size), an entry with an absolute path, a drive or
    a '..' component, a symbolic link; then a modelDescription.xml with a DOCTYPE (entities)."""
    limit = max_unpacked_bytes()
    total = 0
    for info in z.infolist():
        n = info.filename
        parts = n.replace("\\", "/").split("/")
        if n.startswith(("/", "\\")) or DRIVE.match(n) or ".." in parts:
            raise FmuFileError(f"{name}: refused: the archive's entry {n!r} points outside its folder "
                               f"(an absolute path or '..')")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise FmuFileError(f"{name}: refused: the archive's entry {n!r} is a symbolic link")
        total += info.file_size
        if total > limit:
            raise FmuFileError(f"{name}: refused: the archive unpacks to more than {limit} bytes (the limit; "
                               f"${MAX_BYTES_ENV} sets another)")
    if "modelDescription.xml" not in z.namelist():
        raise FmuFileError(f"{name}: not an FMU (no modelDescription.xml)")
    check_xml(z.read("modelDescription.xml"), f"{name}: modelDescription.xml")


class _Refused(Exception):
    pass


def check_xml(data: bytes, name: str) -> None:
    """Refuse an XML document with a document type declaration (what internal or external
    entities need: an entity expansion bomb, a file read through an external entity); the
    check parses with expat, so no encoding hides it."""
    from xml.parsers import expat

    def refuse(*_: Any) -> None:
        raise _Refused

    p = expat.ParserCreate()
    p.StartDoctypeDeclHandler = refuse
    p.EntityDeclHandler = refuse
    try:
        p.Parse(data, True)
    except _Refused:
        raise FmuFileError(f"{name}: refused: it has a DOCTYPE (entity declarations are not read)") from None
    except expat.ExpatError as exc:
        raise FmuFileError(f"{name}: unreadable ({exc})") from None


def check_binary(z: zipfile.ZipFile, md: Any, name: str) -> None:
    """Refuse an FMU without a binary for this platform (before extracting it)."""
    check_platform_binary(z, md.fmiVersion, md.coSimulation.modelIdentifier, name)


def check_platform_binary(z: zipfile.ZipFile, fmi_version: str, model_identifier: str, name: str) -> None:
    import fmpy
    folder = fmpy.platform if fmi_version == "2.0" else fmpy.platform_tuple
    want = f"binaries/{folder}/{model_identifier}{fmpy.sharedLibraryExtension}"
    if want not in z.namelist():
        have = sorted({n.split("/")[1] for n in z.namelist() if n.startswith("binaries/") and n.count("/") >= 2})
        raise FmuFileError(f"{name}: no binary for this platform ({want} missing; it has "
                           f"{', '.join(have) or 'no binaries'})")


def check_fmu_bytes(data: bytes, name: str) -> None:
    """check_archive of an FMU held in memory (a campaign worker's, before it writes the file),
    and its binary for this platform (a worker's platform may be another than the client's)."""
    import io
    import xml.etree.ElementTree as ET
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            check_archive(z, name)
            root = ET.fromstring(z.read("modelDescription.xml"))   # no DOCTYPE: check_archive
            cs = root.find("CoSimulation")
            if cs is None or "modelIdentifier" not in cs.attrib:
                raise FmuFileError(f"{name}: not a co-simulation FMU")
            check_platform_binary(z, root.get("fmiVersion", ""), cs.attrib["modelIdentifier"], name)
    except zipfile.BadZipFile as exc:
        raise FmuFileError(f"{name}: not an FMU ({exc})") from None
    except ET.ParseError as exc:
        raise FmuFileError(f"{name}: modelDescription.xml unreadable ({exc})") from None


def check_fmu_file(path: Path) -> None:
    if not path.is_file():
        raise FmuFileError(f"{path}: no such FMU file (run ./build.sh first?)")
    if not zipfile.is_zipfile(path):
        raise FmuFileError(f"{path}: not an FMU (not a zip archive)")
    try:
        with zipfile.ZipFile(path) as z:
            check_archive(z, str(path))   # before testzip(), which decompresses every entry
            bad = z.testzip()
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
    if md.fmiVersion not in VERSIONS or md.coSimulation is None:
        raise FmuFileError(f"{p}: not an FMI 2.0 or FMI 3.0 co-simulation FMU "
                           f"(fmiVersion {md.fmiVersion}{'' if md.coSimulation else ', no CoSimulation'})")
    return md


def file_version(path: Path) -> tuple[str, int, int]:
    """(resolved path, size, modification time in ns): what the caches of this module are keyed
    by (a changed file is another version: read and extracted again)."""
    try:
        st = path.stat()
    except OSError:
        check_fmu_file(path)  # raises the clear error
        raise
    return str(path.resolve()), st.st_size, st.st_mtime_ns


def model_description(path: str | Path) -> Any:
    """The checked model description of the FMU file at path (FmuFileError when it is unusable)."""
    return _checked_description(*file_version(Path(path)))


EXTRACT_PREFIX = "harness-fmu-"
LOCK_NAME = ".harness-lock"   # in each extraction folder, locked (flock) by the process that made it
_HELD_LOCKS: list[int] = []    # this process's lock file descriptors: released when it ends, however


@lru_cache(maxsize=1)
def sweep_stale_extractions() -> int:
    """Remove the extraction folders no running process holds (a killed worker's: a normal exit
    removes its own); once per process, before its first extraction. A folder's lock is released
    by the kernel when its process dies (and held by a forked child still running), so this
    needs no process ids, which another container sharing the temp directory would not see. Not
    on Windows (no flock): the folders of killed processes stay there. The number removed."""
    if fcntl is None:
        return 0
    n = 0
    for d in Path(tempfile.gettempdir()).glob(EXTRACT_PREFIX + "*"):
        try:
            fd = os.open(d / LOCK_NAME, os.O_RDWR)
        except OSError:
            continue            # no lock file: not (yet) an extraction
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            continue            # held: its process runs
        finally:
            os.close(fd)
        shutil.rmtree(d, ignore_errors=True)
        n += 1
    return n


@lru_cache(maxsize=8)
def _extracted(path: str, size: int, mtime_ns: int, md: Any) -> Path:
    """One version of an FMU file, extracted once per process (a campaign's worker loads the
    same two FMUs for every run: unzipping all five platforms' binaries was 26 ms a run). The
    folder is removed when the process that made it exits (not by a forked child), or by a later
    process when it was killed (sweep_stale_extractions)."""
    sweep_stale_extractions()
    where = Path(tempfile.mkdtemp(prefix=EXTRACT_PREFIX))
    try:
        if fcntl is not None:
            fd = os.open(where / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o600)
            fcntl.flock(fd, fcntl.LOCK_EX)
            _HELD_LOCKS.append(fd)
        with zipfile.ZipFile(path) as z:
            check_archive(z, path)          # the file checked when it was read may have changed since
            check_binary(z, md, path)
            z.extractall(where)
    except FmuFileError:
        shutil.rmtree(where, ignore_errors=True)
        raise
    except (OSError, zipfile.BadZipFile) as exc:
        shutil.rmtree(where, ignore_errors=True)
        raise FmuFileError(f"{path}: cannot extract ({exc})") from exc
    owner = os.getpid()
    atexit.register(lambda: os.getpid() == owner and shutil.rmtree(where, ignore_errors=True))
    _OWN_EXTRACTIONS.add(str(where))
    return where


_OWN_EXTRACTIONS: set[str] = set()   # the folders _extracted made (never written again after it)


def extracted(path: str | Path) -> Path:
    """The folder the FMU file at path is extracted to in this process (shared by its instances,
    which then share one loaded library; our FMUs keep no global state). A changed file (size or
    modification time) is extracted again."""
    return described(Path(path))[1]


def described(path: Path) -> tuple[Any, Path]:
    """(model description, extraction folder) of the FMU file at path, from one stat and one
    resolve of it (a missing, broken or hostile file: the clear error)."""
    version = file_version(path)
    md = _checked_description(*version)
    return md, _extracted(*version, md)


def fmi_version(path: str | Path) -> str:
    """The fmiVersion of the FMU file at path: "2.0" or "3.0"."""
    return model_description(path).fmiVersion


def _fmi2_callbacks(fmu: Fmu, echo: Callable[[LogRecord], None] | None) -> None:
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


def _fmi3_callbacks(fmu: Fmu, echo: Callable[[LogRecord], None] | None) -> None:
    """FMI 3.0's logger: no instance name (this instance's), finished text (no format)."""
    def logger(env, status, category, message):  # noqa: ANN001 (ctypes callback)
        rec = LogRecord(instance=fmu.instance_name, status=int(status),
                        category=(category or b"").decode(errors="replace"),
                        message=(message or b"").decode(errors="replace"))
        fmu.log.append(rec)
        if echo is not None:
            echo(rec)

    fmu.logger = logger
    fmu.callbacks = fmi3LogMessageCallback(logger)
    fmu.keep_alive = [logger, fmu.callbacks]


def function_table(slave: Any) -> dict[str, Any]:
    """fmpy's table of a slave's loaded FMI functions, {name: ctypes function}: the one read of
    fmpy's internals (its slaves keep no public one)."""
    return slave._functions


# fmpy's slave classes introspect the signature of every FMI method for every new instance (about
# 6 ms each, 38 instances in a paper run, a third of them before the workers start); the
# signatures belong to the class. These subclasses do fmpy's introspection for the first instance
# of their class and give the next ones the same prototypes (tests/test_fmu_loading.py: the same
# table as fmpy's own).
_PROTOTYPES: dict[type, dict[str, tuple[Any, Any, Any]]] = {}


# A binary of one of this process's own extractions stays loaded once its first instance has
# loaded it (one dlopen of it held here, never closed), and its FMI functions, with their
# prototypes, are looked up once: the later instances of that binary take the loaded library and
# the function table as they are (no dlopen, ctypes library object and lookups again, and no
# unmapping when freed: 0.7 ms of a campaign run's two instances) and their free() unloads
# nothing. Each instance is still its own fmi2Instantiate / fmi3InstantiateCoSimulation, so
# nothing but the loaded code is kept from one instance to the next (our FMUs keep no global
# state). Keyed by the extraction folder and the slave class: _extracted makes one folder per
# version of an FMU file (resolved path, size, modification time) and never writes into it again,
# so a library file under it is one binary for the process's life. A caller's own unzip_dir is not
# kept (its files may change between loads: fmpy loads and unloads the binary for each instance).
_LIBRARIES: dict[tuple[str, type], tuple[Any, dict[str, Any]]] = {}
# Windows deletes no loaded DLL: there the binaries are not kept, so that the process's
# extraction folders can still be removed when it exits (its instances all freed by then)
KEEP_LOADED = os.name != "nt"


class _Prototyped:
    def __init__(self, **kwargs: Any) -> None:
        kept = _LIBRARIES.get((str(kwargs["unzipDirectory"]), type(self)))
        if kept is None:
            super().__init__(**kwargs)  # type: ignore[call-arg] (fmpy's: dlopen, _loadFunctions)
            return
        # what fmpy's _FMU.__init__ sets (tests/test_fmu_loading.py: the same attributes), on the
        # kept library
        self.guid, self.modelIdentifier = kwargs["guid"], kwargs["modelIdentifier"]
        self.unzipDirectory = kwargs["unzipDirectory"]
        name = kwargs.get("instanceName")
        self.instanceName = name if name is not None else self.modelIdentifier
        self.fmiCallLogger, self.requireFunctions = None, True
        self.dll, self._functions = kept[0], dict(kept[1])
        self.component, self.callbacks = None, None

    def freeLibrary(self) -> None:  # noqa: N802 (fmpy's name)
        kept = _LIBRARIES.get((str(self.unzipDirectory), type(self)))  # type: ignore[attr-defined]
        if kept is None or kept[0] is not self.dll:  # type: ignore[attr-defined]
            super().freeLibrary()  # type: ignore[misc] (the instance's own dlopen)

    def _loadFunctions(self) -> None:  # noqa: N802 (fmpy's name)
        known = _PROTOTYPES.get(type(self))
        if known is None:
            super()._loadFunctions()  # type: ignore[misc]
            _PROTOTYPES[type(self)] = {name: (f.argnames, f.argtypes, f.restype)
                                       for name, f in function_table(self).items()}
        else:
            for name, (argnames, argtypes, restype) in known.items():
                c_fun = getattr(self.dll, name)  # type: ignore[attr-defined]
                c_fun.argnames, c_fun.argtypes, c_fun.restype = argnames, argtypes, restype
                function_table(self)[name] = c_fun
        folder = str(self.unzipDirectory)  # type: ignore[attr-defined]
        if KEEP_LOADED and folder in _OWN_EXTRACTIONS:
            # the functions of this instance's dlopen stay valid: the pin keeps the binary loaded
            lib = library_file(folder, self.modelIdentifier, isinstance(self, FMU3Slave))  # type: ignore[attr-defined]
            pin = ctypes.CDLL(lib)
            _LIBRARIES[(folder, type(self))] = (pin, dict(function_table(self)))


def library_file(folder: str, model_identifier: str, fmi3: bool) -> str:
    """The binary for this platform in an FMU's extraction folder (where fmpy loads it from)."""
    import fmpy
    platform = fmpy.platform_tuple if fmi3 else fmpy.platform
    return os.path.join(folder, "binaries", platform, model_identifier + fmpy.sharedLibraryExtension)


# (fmpy picks the functions' prefix from the class name: it must start with FMU2 / FMU3)
class FMU2SlavePrototyped(_Prototyped, FMU2Slave):
    """fmpy's FMU2Slave, introspecting its FMI functions' prototypes once per process (and
    loading the binary of an extraction of its own once: _LIBRARIES)."""


class FMU3SlavePrototyped(_Prototyped, FMU3Slave):
    """fmpy's FMU3Slave, introspecting its FMI functions' prototypes once per process (and
    loading the binary of an extraction of its own once: _LIBRARIES)."""


# fmpy loads a binary with os.chdir to its folder and back: the working directory is the
# process's, so two threads loading at once could leave it in an FMU's folder
_LOADING = threading.Lock()


def load(path: str | Path, instance_name: str, logging_on: bool = False,
         echo: Callable[[LogRecord], None] | None = None, *, unzip_dir: str | Path | None = None,
         guid: str | None = None, instantiate: bool = True) -> Fmu:
    """Extract, read, load and instantiate (the FMU is then in the 'instantiated' state); FMI 2.0
    or FMI 3.0, from the model description's fmiVersion.

    unzip_dir: an FMU already extracted there (the directory is then the caller's; default: the
    process's own extraction of the file, extracted(); either way instances on one directory
    share one loaded library and free() removes nothing); guid: instantiate with
    another GUID (instantiation token) than the model description's (a conformance test's wrong
    one); instantiate: False loads the binary only (then fmu.instantiate(), or a raw
    fmi2Instantiate / fmi3InstantiateCoSimulation with fmu.callbacks, is the caller's)."""
    path = Path(path)
    if unzip_dir is None:
        md, where = described(path)
    else:
        md, where = model_description(path), Path(unzip_dir)
    fmi = VERSIONS[md.fmiVersion]

    try:
        with _LOADING:
            slave = (FMU3SlavePrototyped if fmi == 3 else FMU2SlavePrototyped)(
                guid=guid or md.guid, unzipDirectory=str(where), modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName=instance_name)
    except Exception as exc:
        raise FmuFileError(f"{path}: cannot load the binary ({exc})") from exc
    fmu = Fmu(path=path, instance_name=instance_name, model_description=md, slave=slave,
              vr={v.name: v.valueReference for v in md.modelVariables}, unzip_dir=where, fmi=fmi)
    (_fmi3_callbacks if fmi == 3 else _fmi2_callbacks)(fmu, echo)
    if not instantiate:
        return fmu
    try:
        fmu.instantiate(logging_on)
    except Exception as exc:
        msgs = "; ".join(fmu.messages()) or "no message"
        slave.freeLibrary()
        raise FmuFileError(f"{path}: {fmu.function_name('instantiate')} failed ({msgs})") from exc
    return fmu
