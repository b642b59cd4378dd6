"""Uncertainty bands: seeded samples of what the paper leaves open, and their summaries.

The paper's experiment runs on a real LWR4+ whose joint armature and friction, and whose
controller model, it does not state; its incision's stiffness and its sensors' noise and
delay are not given either. rcmkit's dynamic regime fixes each at one assumed value
(docs/DYNAMICS.md). A band replaces that single number by a seeded sample of the ranges
below, drawn uniformly and independently per sample:

==================== ================================ =====================================
parameter            range                            acts on
==================== ================================ =====================================
armature_scale       0.5 - 1.5 (± 50 %)               the arm's reflected rotor inertia
friction_scale       0.5 - 1.5 (± 50 %)               the arm's viscous joint friction
mass_scale           1 ± tol (a family: 5 %, 10 %)    the controller model's masses/inertias
incision_stiffness   300 - 3000 N/m                   the lateral spring at the trocar
sensor_noise         0 - 1e-4 rad (std. deviation)    measured joint positions (seeded)
delay_ticks          0, 1 or 2                        ticks before a torque is applied
==================== ================================ =====================================

:func:`uncertainty_variants` turns them into Monte Carlo variants
(:class:`toolkit.experiments.montecarlo.Variant`); :func:`band` summarises a figure over the
samples (median and 5-95 % percentiles). The same arguments give the same samples in every
process.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from toolkit.experiments.montecarlo import Variant
from toolkit.experiments.sweep import task_seed

#: parameter -> (low, high) of its uniform draw (``delay_ticks``: an integer in [low, high])
PAPER_RANGES: dict[str, tuple[float, float]] = {
    "armature_scale": (0.5, 1.5),
    "friction_scale": (0.5, 1.5),
    "incision_stiffness": (300.0, 3000.0),
    "sensor_noise": (0.0, 1e-4),
    "delay_ticks": (0, 2),
}
#: the controller-model mass families: name -> relative tolerance
MASS_FAMILIES: dict[str, float] = {"masses ±5 %": 0.05, "masses ±10 %": 0.10}


@dataclass(frozen=True)
class Sample:
    """One drawn sample: its Monte Carlo variant and the values drawn for it."""

    variant: Variant
    values: dict[str, float]


def uncertainty_variants(n: int, mass_tol: float, *, seed: int = 0,
                         problem: str = "paper_sinusoid_dynamic", duration: float | None = None,
                         ranges: Mapping[str, tuple[float, float]] | None = None,
                         family: str = "") -> list[Sample]:
    """``n`` seeded samples of :data:`PAPER_RANGES` with controller masses in 1 ± ``mass_tol``.

    Args:
        n: number of samples.
        mass_tol: relative tolerance of the controller model's masses (0.05: ±5 %).
        seed: the draw's seed (the same seed gives the same samples).
        problem: a dynamic-regime problem (its armature and friction are the nominal values).
        duration: override the problem's duration [s].
        ranges: replaces :data:`PAPER_RANGES` (same keys).
        family: a prefix for the variant keys (e.g. the family's name).
    """
    from toolkit.problem import load_problem

    rg = dict(PAPER_RANGES if ranges is None else ranges)
    base = load_problem(problem)
    arm0 = np.asarray(base.dynamics.armature, dtype=float)
    fv0 = np.asarray(base.dynamics.friction_viscous, dtype=float)
    rng = np.random.default_rng(seed)
    tag = "".join(c if c.isalnum() else "-" for c in family).strip("-") or "u"
    out = []
    for i in range(n):
        key = f"{tag}-s{seed}-{i:04d}"
        v = {"mass_scale": float(rng.uniform(1.0 - mass_tol, 1.0 + mass_tol)),
             "armature_scale": float(rng.uniform(*rg["armature_scale"])),
             "friction_scale": float(rng.uniform(*rg["friction_scale"])),
             "incision_stiffness": float(rng.uniform(*rg["incision_stiffness"])),
             "sensor_noise": float(rng.uniform(*rg["sensor_noise"])),
             "delay_ticks": float(rng.integers(int(rg["delay_ticks"][0]), int(rg["delay_ticks"][1]) + 1))}
        dist: dict[str, Any] = {"mass_scale": v["mass_scale"],
                                "incision_stiffness": v["incision_stiffness"],
                                "sensor_noise": v["sensor_noise"], "noise_seed": task_seed(key, seed),
                                "delay_ticks": int(v["delay_ticks"])}
        changes: dict[str, Any] = {"dynamics": {
            "regime": "dynamic", "armature": (arm0 * v["armature_scale"]).tolist(),
            "friction_viscous": (fv0 * v["friction_scale"]).tolist(), "disturbances": dist}}
        if duration is not None:
            changes["duration"] = float(duration)
        out.append(Sample(Variant(key, problem, changes), v))
    return out


def band(values: Sequence[float | None]) -> dict[str, float | int]:
    """Median and 5-95 % band of the finite values, with their count ``n`` (NaN when none)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size == 0:
        return {"n": 0, "median": float("nan"), "p5": float("nan"), "p95": float("nan")}
    p5, med, p95 = np.percentile(x, [5, 50, 95])
    return {"n": int(x.size), "median": float(med), "p5": float(p5), "p95": float(p95)}
