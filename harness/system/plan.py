"""CasePlan: everything one worker needs to run one case (picklable, no FMU in it).

The generic fields come from the scenario; ``h``, ``h_lim``, ``n_steps``, ``step_note`` and
``options`` are filled in by the coupling scheme's step policy (harness/coupling), which alone
knows what its options mean.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from harness.system import trajectory as trajmod


@dataclass
class CasePlan:
    index: int
    name: str
    group: str
    beta: float
    q_tilde0_deg: list[float]
    q0: list[float]
    q_d0: list[float]
    T: float
    plant_path: str
    controller_path: str
    plant_overrides: dict[str, float]
    controller_overrides: dict[str, float]
    tau_dist: list[float]
    trajectory_spec: dict[str, Any]
    trajectory_base: str | None
    trajectory_description: dict[str, Any]
    divergence: dict[str, float]
    h_requested: float | None
    h_fraction: float
    allow_unstable: bool
    max_rows: int
    max_dt: float
    log_per_decade: int = 100
    csv: str = ""
    coupling: str = "gauss-seidel"   # a name of harness.coupling.SCHEMES
    loop: str = "c"                  # "c": the scheme's C kernel; "python": its reference loop
    step: dict[str, Any] = field(default_factory=dict)   # the scenario's step table, for the scheme
    drive: dict[str, Any] = field(default_factory=dict)  # the scenario's drive table ({}: the ideal loop)
    # filled in by the scheme's step policy (Scheme.plan)
    h: float = 0.0
    h_lim: float = 0.0
    n_steps: int = 0
    stride: int = 1
    gamma_I: float = 0.0
    step_note: str = ""
    warnings: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)  # the scheme's own, from its step policy

    @property
    def sample_period(self) -> float | None:
        """The drive's sample period (the explicit schemes' step), or None."""
        return self.drive.get("sample_period_s")

    def make_trajectory(self) -> trajmod.Trajectory:
        base = Path(self.trajectory_base) if self.trajectory_base else None
        return trajmod.from_spec(self.trajectory_spec, base)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
