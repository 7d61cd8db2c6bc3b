"""The FMI 3.0 names of the FMI 2.0 functions the tests look for in log lines.

The FMUs of both versions are loaded and driven by harness.system.fmu.Fmu (its version-neutral
calls); what stays here is test plumbing: `FMI3_NAMES` maps an FMI 2.0 function name that a test
expects in a log line to the FMI 3.0 function that does the same (and so names itself in the FMI
3.0 FMU's messages), and `rename()` applies it for an FMU of version 3.
"""
from __future__ import annotations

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
