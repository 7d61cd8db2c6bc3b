"""The one word of a check row, the same in the console, report.md, checks.json and the JUnit file.

A row reads FAIL only when it makes the command exit 1. Theorem 2's hypotheses (kind
"hypothesis") decide the exit status only with --require-guarantee; without it a failed
hypothesis row reads NOT GUARANTEED (the bound (40), Remark 2 and Corollary 1 were observed on
the runs, not guaranteed), never FAIL.
"""
from __future__ import annotations

from typing import Any

PASS, FAIL, NOT_APPLICABLE, NOT_GUARANTEED = "PASS", "FAIL", "n/a", "NOT GUARANTEED"


def kind(check: Any) -> str:
    return getattr(check, "kind", "observed")


def decides_exit(check: Any, require_guarantee: bool = False) -> bool:
    """Whether this row, failed, makes the command exit 1."""
    return require_guarantee or kind(check) == "observed"


def word(check: Any, require_guarantee: bool = False) -> str:
    if not getattr(check, "applicable", True):
        return NOT_APPLICABLE
    if check.passed:
        return PASS
    return FAIL if decides_exit(check, require_guarantee) else NOT_GUARANTEED


def failed(checks: list, require_guarantee: bool = False) -> list:
    """The rows that make the command exit 1."""
    return [c for c in checks if not c.passed and decides_exit(c, require_guarantee)]
