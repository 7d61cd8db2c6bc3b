"""The functions an FMU's binary must export, read from the FMI headers fmpy ships (not a list of ours).

FMI 2.0 (co-simulation): the common functions and the co-simulation ones of fmi2Functions.h, not
the model-exchange block. FMI 3.0: every function fmi3Functions.h declares (the header declares
the full set for every interface type; fmpy's FMU3Slave binds all of them, as the Reference FMUs
export them all); the model-exchange and scheduled-execution ones refuse at run time.
"""
from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path


def fmi_header(name: str) -> Path:
    import fmpy
    return Path(fmpy.__file__).parent / "c-code" / name


@lru_cache(maxsize=2)
def required_functions(fmi: int) -> frozenset[str]:
    text = fmi_header(f"fmi{fmi}Functions.h").read_text()
    decl = re.compile(rf"^\s*FMI{fmi}_Export\s+fmi{fmi}\w+TYPE\s+(fmi{fmi}\w+)\s*;", re.M)
    if fmi == 2:
        # the declarations (after the typedef includes), without the model-exchange block
        body = text[text.index("FMI2_Export fmi2GetTypesPlatformTYPE"):]
        me = body.index("Functions for FMI2 for Model Exchange")
        cs = body.index("Functions for FMI2 for Co-Simulation")
        body = body[:me] + body[cs:]
        names = decl.findall(body)
    else:
        names = decl.findall(text)
    assert len(names) > 20, f"could not read the declarations of fmi{fmi}Functions.h"
    return frozenset(names)
