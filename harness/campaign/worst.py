"""The worst case: a local search of the uncertainty box from the worst samples (on a worker).

The box is the unit cube of the spec's sampled coordinates; Nelder-Mead (scipy, with the cube
as bounds) maximises the chosen metric of one run at the start's beta, at most ``max_evals``
co-simulations. A run that diverges or fails counts as the worst possible (+inf) and ends the
search there: that plant or initial error breaks the loop. Deterministic: the same start gives
the same evaluations, bit for bit.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from harness.campaign.worker import FmuBlob, one_run


def search(spec: Any, start: dict[str, Any], metric: str, max_evals: int, plant: FmuBlob,
           controller: FmuBlob) -> dict[str, Any]:
    """start: {"sample", "beta", "u" (unit-cube point)}; the best point found and its record."""
    from scipy.optimize import minimize
    p, c = plant.path(), controller.path()
    beta = float(start["beta"])
    best: dict[str, Any] = {"value": -math.inf}
    evals = [0]

    class Broke(Exception):
        pass

    def objective(u: np.ndarray) -> float:
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        vals = spec.values(u)
        rec, _, _ = one_run(spec, tuple(vals), beta, p, c)
        evals[0] += 1
        v = float(rec[metric]) if rec["status"] == "ok" else math.inf
        if v > best["value"]:
            best.update(value=v, u=u.tolist(), values=vals, record=rec)
        if not math.isfinite(v):
            raise Broke
        return -v

    u0 = np.asarray(start["u"], dtype=float)
    if max_evals > 0 and len(u0):
        try:
            minimize(objective, u0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * len(u0),
                     options={"maxfev": max_evals, "xatol": 1e-4, "fatol": 1e-9, "adaptive": len(u0) > 3})
        except Broke:
            pass
    if "record" not in best:
        try:
            objective(u0)
        except Broke:
            pass
    return {"start_sample": start["sample"], "beta": beta, "metric": metric, "evaluations": evals[0],
            "start_value": start.get("value"), "value": best["value"], "u": best["u"], "values": best["values"],
            "record": best["record"]}
