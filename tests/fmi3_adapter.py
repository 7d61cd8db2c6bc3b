"""FMI 3.0 FMUs behind the interface the FMI 2.0 tests use, so one conformance suite runs over both.

`Slave3` wraps fmpy's FMU3Slave with the method names of FMU2Slave that the tests call
(setupExperiment keeps the start time for fmi3EnterInitializationMode, getReal is getFloat64,
getFMUstate is getFMUState, ...). `Fmu3` is harness.system.fmu.Fmu's counterpart (names, log
records, get/set). `FMI3_NAMES` maps the FMI 2.0 function names the tests look for in log lines to
the FMI 3.0 function that does the same; `rename()` applies it.
"""
from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from fmpy import extract, read_model_description
from fmpy.fmi3 import FMU3Slave

FMI3_NAMES = {
    "fmi2GetReal": "fmi3GetFloat64",
    "fmi2SetReal": "fmi3SetFloat64",
    "fmi2SetupExperiment": "fmi3EnterInitializationMode",
    "fmi2EnterInitializationMode": "fmi3EnterInitializationMode",
    "fmi2ExitInitializationMode": "fmi3ExitInitializationMode",
    "fmi2DoStep": "fmi3DoStep",
    "fmi2Terminate": "fmi3Terminate",
    "fmi2Reset": "fmi3Reset",
    "fmi2Instantiate": "fmi3InstantiateCoSimulation",
    "fmi2GetFMUstate": "fmi3GetFMUState",
    "fmi2SetFMUstate": "fmi3SetFMUState",
    "fmi2FreeFMUstate": "fmi3FreeFMUState",
    "fmi2SerializeFMUstate": "fmi3SerializeFMUState",
    "fmi2DeSerializeFMUstate": "fmi3DeserializeFMUState",
    "fmi2SerializedFMUstateSize": "fmi3SerializedFMUStateSize",
    "fmi2SetDebugLogging": "fmi3SetDebugLogging",
}


def rename(word: str, fmi: int) -> str:
    return FMI3_NAMES.get(word, word) if fmi == 3 else word


@dataclass
class LogRecord3:
    instance: str
    status: int
    category: str
    message: str


class Slave3:
    """FMU3Slave with FMU2Slave's method names (those the tests use)."""

    def __init__(self, slave: FMU3Slave) -> None:
        self.s = slave
        self.start_time = 0.0
        self.stop_time: float | None = None

    def __getattr__(self, name: str):  # noqa: ANN204 (everything else: FMU3Slave's own)
        return getattr(self.s, name)

    @property
    def component(self):  # noqa: ANN201
        return self.s.component

    def setupExperiment(self, tolerance=None, startTime=0.0, stopTime=None) -> None:  # noqa: ANN001
        self.start_time, self.stop_time = startTime, stopTime

    def enterInitializationMode(self) -> None:
        self.s.enterInitializationMode(startTime=self.start_time, stopTime=self.stop_time)

    def getReal(self, vr: Sequence[int]) -> list[float]:
        return self.s.getFloat64(list(vr))

    def setReal(self, vr: Sequence[int], values: Sequence[float]) -> None:
        self.s.setFloat64(list(vr), list(values))

    def doStep(self, t: float, h: float, noSetFMUStatePriorToCurrentPoint: bool = True):  # noqa: ANN201
        return self.s.doStep(t, h, noSetFMUStatePriorToCurrentPoint)

    def getFMUstate(self):  # noqa: ANN201
        return self.s.getFMUState()

    def setFMUstate(self, state) -> None:  # noqa: ANN001
        self.s.setFMUState(state)

    def freeFMUstate(self, state) -> None:  # noqa: ANN001
        self.s.freeFMUState(state)

    def serializeFMUstate(self, state) -> bytes:  # noqa: ANN001
        return self.s.serializeFMUState(state)

    def deSerializeFMUstate(self, data: bytes, state=None):  # noqa: ANN001, ANN201
        return self.s.deserializeFMUState(data, state)


@dataclass
class Fmu3:
    """One instance of an FMI 3.0 co-simulation FMU, addressed by variable names."""

    path: Path
    instance_name: str
    model_description: object
    slave: Slave3
    vr: dict[str, int]
    unzip_dir: Path | None
    log: list[LogRecord3] = field(default_factory=list)
    fmi: int = 3
    instantiated: bool = False
    _callback: object = None

    @property
    def guid(self) -> str:
        return self.model_description.guid

    def get(self, names: Sequence[str]) -> list[float]:
        return list(self.slave.getReal([self.vr[n] for n in names]))

    def set(self, values: dict[str, float]) -> None:
        self.slave.setReal([self.vr[n] for n in values], [float(v) for v in values.values()])

    def variables(self, causality: str | None = None) -> list:
        return [v for v in self.model_description.modelVariables if causality is None or v.causality == causality]

    def start_values(self, causality: str = "parameter") -> dict[str, float]:
        return {v.name: float(v.start) for v in self.variables(causality) if v.start is not None}

    def messages(self, min_status: int = 0) -> list[str]:
        return [r.message for r in self.log if r.status >= min_status]

    def logger(self) -> Callable:
        def log_message(env, status, category, message):  # noqa: ANN001 (ctypes callback)
            self.log.append(LogRecord3(self.instance_name, int(status), (category or b"").decode(),
                                       (message or b"").decode()))
        return log_message

    def instantiate(self, logging_on: bool = False, **kwargs) -> None:  # noqa: ANN003
        self.slave.s.instantiate(loggingOn=logging_on, logMessage=self.logger(), **kwargs)
        self.instantiated = True

    def free(self) -> None:
        try:
            if self.instantiated:
                self.slave.s.freeInstance()
            else:
                self.slave.s.freeLibrary()
        finally:
            if self.unzip_dir is not None:
                shutil.rmtree(self.unzip_dir, ignore_errors=True)


def load3(path: Path, name: str, logging_on: bool = False, unzip: Path | None = None,
          guid: str | None = None, instantiate: bool = True) -> Fmu3:
    """An instance of the FMI 3.0 FMU at path (unzipped to its own folder unless unzip is given)."""
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0", f"{path} is not an FMI 3.0 FMU"
    own = unzip is None
    folder = Path(extract(str(path), unzipdir=tempfile.mkdtemp(prefix="fmi3_"))) if own else unzip
    slave = FMU3Slave(guid=guid or md.guid, unzipDirectory=str(folder),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    f = Fmu3(path=path, instance_name=name, model_description=md, slave=Slave3(slave),
             vr={v.name: v.valueReference for v in md.modelVariables}, unzip_dir=folder if own else None)
    if instantiate:
        f.instantiate(logging_on)
    return f


def raw3_instances(fmu_path: Path, unzip_dir: Path) -> Iterator[Callable[..., Fmu3]]:
    """For a fixture: factory(name, guid=None, instantiate=True) -> Fmu3, all on one loaded library."""
    unzip = Path(extract(str(fmu_path), unzipdir=str(unzip_dir)))
    made: list[Fmu3] = []

    def factory(name: str, guid: str | None = None, instantiate: bool = True) -> Fmu3:
        f = load3(fmu_path, name, unzip=unzip, guid=guid, instantiate=instantiate)
        made.append(f)
        return f

    yield factory
    for f in reversed(made):
        f.free()

