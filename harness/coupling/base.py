"""The interface of a coupling scheme (libcosim's algorithm): it owns the stepping and the
variable transfer between the two FMUs, hands every row it computes to the observers, and records
nothing itself. It writes no file and knows neither the CLI nor the checks nor the report.

A scheme has
- ``limit(cp)``: its step limit for an initialised pair (inf when it has none);
- ``plan(plan, cp)``: its step policy, filling in h, n_steps, step_note and its own options;
- ``run(cp, plan, observers)``: the run over [0, T]; its own summary fields (counts, steps);
- ``divergence_hint(plan)``: what to add to a divergence message (a step above its limit).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

from harness.observe.observers import Observer
from harness.system.errors import InputError
from harness.system.pair import Coupled
from harness.system.plan import CasePlan

LOOPS = ("c", "python")   # every scheme: its C kernel, or its Python reference loop (bitwise the same)
MAX_STEPS = 2_000_000_000
DEFAULT_H_NO_LIMIT = 1e-4    # default h when gamma_I <= R (no current-loop limit)


class Scheme(ABC):
    name: str = ""
    description: str = ""     # one line for the summary and the report
    fixed_steps: bool = True  # every step h (else variable macro steps)

    @abstractmethod
    def limit(self, cp: Coupled) -> float:
        """The step limit of this scheme for the pair."""

    @abstractmethod
    def plan(self, plan: CasePlan, cp: Coupled) -> None:
        """The step policy: plan.h_lim, h, n_steps, step_note and plan.options."""

    @abstractmethod
    def run(self, cp: Coupled, plan: CasePlan, observers: Observer) -> dict[str, Any]:
        """Run [0, T], every row through the observers; the scheme's own summary fields."""

    def divergence_hint(self, plan: CasePlan) -> str:
        return ""

    def check_loop(self, plan: CasePlan) -> None:
        if plan.loop not in LOOPS:
            raise InputError(f"{plan.name}: loop = {plan.loop!r}: expected one of {', '.join(LOOPS)}")


def sampled_step(T: float, period: float, h_lim: float, what: str, scheme: str) -> tuple[float, int, str, list[str]]:
    """(h, n_steps, note, warnings) of a sampled drive: h is the drive's period, a fact of the
    hardware, so a period above h_lim is a warning, not a refusal; the run ends at n h <= T."""
    n = max(1, math.floor(T / period * (1.0 + 1e-12)))
    if n > MAX_STEPS:
        raise InputError(f"{what}: T / h = {T:g} / {period:.3g} needs {n:.3g} steps, more than {MAX_STEPS:.0e}")
    note = f"the drive's sample period {period:.6g} s"
    if n * period < T * (1.0 - 1e-12):
        note += f", the run ends at {n} h = {n * period:.9g} s"
    warnings = []
    if period > h_lim:
        warnings.append(f"{what}: the drive's sample period h = {period:.4g} s is {period / h_lim:.3g} x the "
                        f"stability limit of the {scheme} coupling with these gains, h_lim = {h_lim:.4g} s: the "
                        f"sampled current loop is not stable; running anyway (a runaway ends the run), and "
                        f"'python -m harness design --for drive' gives gains for this period")
    return period, n, note, warnings


def choose_step(T: float, h_lim: float, h_requested: float | None, h_fraction: float,
                allow_unstable: bool, what: str = "", scheme: str = "explicit") -> tuple[float, int, str]:
    """(h, n_steps, note): h = T / n <= the target, n an integer; InputError above h_lim
    (the limit of the coupling scheme, named scheme in the message)."""
    pre = f"{what}: " if what else ""
    if h_requested is not None:
        if h_requested > h_lim and not allow_unstable:
            raise InputError(f"{pre}h = {h_requested:.6g} s is above the stability limit of the {scheme} "
                             f"coupling h_lim = {h_lim:.6g} s; use h <= {h_lim:.6g} s "
                             f"(or --allow-unstable-step to run it anyway)")
        target, note = h_requested, f"requested h = {h_requested:.6g} s"
    elif math.isfinite(h_lim):
        target, note = h_fraction * h_lim, f"{h_fraction:g} h_lim"
        if h_fraction > 1.0 and not allow_unstable:
            raise InputError(f"{pre}h = {h_fraction:g} h_lim = {target:.6g} s is above h_lim = {h_lim:.6g} s "
                             f"(use --allow-unstable-step to run it anyway)")
    else:
        target, note = DEFAULT_H_NO_LIMIT, f"no current-loop limit (gamma_I <= R): h = {DEFAULT_H_NO_LIMIT:g} s"
    n = max(1, math.ceil(T / target * (1.0 - 1e-12)))
    if n > MAX_STEPS:
        raise InputError(f"{pre}T / h = {T:g} / {target:.3g} needs {n:.3g} steps, more than {MAX_STEPS:.0e}")
    h = T / n
    if h != target:
        note += f", rounded down to T/{n}"
    return h, n, note
