"""The harness's errors: one line each; the CLI maps them to exit codes."""
from __future__ import annotations


class MasterError(Exception):
    """Base of the master's errors; the message is one line."""


class InputError(MasterError):
    """Bad input: missing/corrupt/wrong FMU, bad parameter, step above the limit (exit 2)."""


class RunError(MasterError):
    """The simulation failed: an FMU returned an error (exit 1)."""


class DivergenceError(RunError):
    """The closed loop diverged: a non-finite or runaway value (exit 1)."""
