"""The coupling schemes, one module each, and their registry: ``SCHEMES`` is the only list of
scheme names (the CLI's choices, the scenario's validation and the planning read it).

    gauss-seidel   explicit.GaussSeidel   a digital controller sampled at 1/h, zero-order hold
    jacobi         explicit.Jacobi        libcosim's scheme: the controller's answer one step late
    newton         newton.Newton          the continuous-time closed loop (implicit, with rollback)
"""
from __future__ import annotations

from harness.coupling.base import LOOPS, Scheme
from harness.coupling.explicit import GaussSeidel, Jacobi
from harness.coupling.newton import Newton
from harness.system.errors import InputError

SCHEMES: dict[str, Scheme] = {s.name: s for s in (GaussSeidel(), Jacobi(), Newton())}
NAMES: tuple[str, ...] = tuple(SCHEMES)
DEFAULT = "gauss-seidel"

__all__ = ["DEFAULT", "LOOPS", "NAMES", "SCHEMES", "Scheme", "scheme"]


def scheme(name: str) -> Scheme:
    """The registered scheme of that name; InputError naming the registered ones otherwise."""
    try:
        return SCHEMES[name]
    except KeyError:
        raise InputError(f"coupling {name!r}: expected one of {', '.join(NAMES)}") from None
