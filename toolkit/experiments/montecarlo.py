"""Monte Carlo of closed-loop runs: many (problem variant, method) runs through one call.

:func:`run_montecarlo` takes a list of :class:`Variant` (a problem and the changes that make
this sample: a duration, ``[dynamics]`` settings and disturbances, TOML overrides, ...) and a
list of method names, and returns one :class:`MonteCarloRow` per (variant, method): the run's
summary (:func:`toolkit.experiments.study.run_task`) split into its *results* (errors,
torques, incision force, statuses: functions of the inputs only) and its *timing* (wall and
tick times, real-time factor, deadline misses: functions of the machine).

Where the runs go is :func:`toolkit.experiments.sweep.run_sweep`'s choice: in this process
(``jobs = 1``), in local worker processes (``jobs > 1`` or -1, joblib's loky), or on a Dask
cluster (``scheduler = "tcp://host:port"``). The results are the same bits whichever way
they ran: every run is deterministic given its parameters (the sensor-noise generator is
seeded from the variant), and every summary takes the same exact JSON round trip.

Compiled code is shared, not rebuilt per run: the dynamic regime's compiled tick
(:mod:`toolkit.sim.dynamics.compiled`) depends on the set-up's structure only, is compiled
once into the user cache (``RCMKIT_CACHE``; before workers start, :func:`run_montecarlo` runs
one tick here so that those sharing the cache folder load it), and each process builds its
Function once and reuses it for every run of that structure, whatever numbers (masses,
friction, stiffness, gains, seeds) the variants change.

:func:`toolkit.experiments.uncertainty.uncertainty_variants` draws seeded families of
model-uncertainty variants, the same family for the same seed in every process.
"""

from __future__ import annotations

import re
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toolkit.experiments.study import run_task
from toolkit.experiments.sweep import SweepRow, run_sweep

#: Summary fields that measure the machine, not the run (kept apart as ``timing``).
TIMING_FIELDS = ("tick_us_median", "tick_us_p99", "tick_us_p999", "tick_us_max", "setup_s",
                 "deadline_us", "deadline_misses", "real_time_factor", "wall_s")
_KEY_BAD = re.compile(r"[^A-Za-z0-9._=+,-]")


@dataclass(frozen=True)
class Variant:
    """One sample of a Monte Carlo: a problem and the changes that make it.

    Attributes:
        key: stable name (letters, digits, ``._=+,-``; others become ``-`` in the sweep key).
        problem: problem name or path.
        changes: :func:`toolkit.experiments.study.run_task` parameters besides ``problem``
            and ``method``: ``duration``, ``dynamics`` (``DynamicsSettings.with_`` changes,
            ``disturbances`` as a dict), ``overrides``, ``toml_changes``, ``problem_changes``,
            ``rcm_form``, ``options`` (keyword arguments of ``toolkit.sim.loop.run``).
    """

    key: str
    problem: str = "paper_sinusoid_dynamic"
    changes: dict = field(default_factory=dict)


@dataclass
class MonteCarloRow:
    """One (variant, method) run.

    Attributes:
        variant, method: what ran.
        status: ``ok`` or ``error`` (then ``error`` says why, one line).
        result: the summary without :data:`TIMING_FIELDS` (None on error).
        timing: those fields.
        cached: read from the sweep cache rather than computed in this call.
    """

    variant: str
    method: str
    status: str
    result: dict | None
    timing: dict
    error: str | None = None
    cached: bool = False


@dataclass
class MonteCarloResult:
    """Rows in (variant, method) order, and the wall time of the call [s]."""

    rows: list[MonteCarloRow]
    wall_s: float
    where: str

    def results(self) -> list[dict | None]:
        """The results alone, in row order (what must not depend on where the runs went)."""
        return [r.result for r in self.rows]

    def column(self, name: str, method: str | None = None) -> np.ndarray:
        """One result field over the ok rows (of ``method`` if given), as floats."""
        return np.array([float(r.result[name]) for r in self.rows
                         if r.status == "ok" and r.result is not None and r.result.get(name) is not None
                         and (method is None or r.method == method)])


def task_key(variant: str, method: str) -> str:
    """The sweep key of a (variant, method) run."""
    return _KEY_BAD.sub("-", f"{variant}+{method}")


def _params(v: Variant, method: str) -> dict:
    p = {"problem": v.problem, "method": method, **v.changes}
    # The per-tick feasibility check is a kinematic-regime diagnosis (a QP per tick); a
    # Monte Carlo of dynamic runs leaves it out unless the variant asks for it.
    p["options"] = {"check_feasibility": False, **dict(v.changes.get("options") or {})}
    return p


def _row(v: Variant, method: str, row: SweepRow) -> MonteCarloRow:
    res = row.result
    if not row.ok or res is None:
        return MonteCarloRow(v.key, method, "error", None, {}, row.error, row.cached)
    result = {k: val for k, val in res.items() if k not in TIMING_FIELDS}
    timing = {k: res[k] for k in TIMING_FIELDS if k in res}
    return MonteCarloRow(v.key, method, "ok", result, timing, None, row.cached)


def _warm(variants: list[Variant], methods: list[str]) -> None:
    """Run one tick of each distinct (problem, dynamics settings) here: compiles what workers load."""
    seen = set()
    for v in variants:
        sig = repr((v.problem, sorted((v.changes.get("dynamics") or {}).keys()),
                    (v.changes.get("dynamics") or {}).get("feedforward"),
                    (v.changes.get("dynamics") or {}).get("integrator")))
        if sig in seen:
            continue
        seen.add(sig)
        p = _params(v, methods[0])
        p["duration"] = 0.002
        run_task(p)


def run_montecarlo(variants: Iterable[Variant | Mapping[str, Any]], methods: Sequence[str], *,
                   jobs: int = 1, scheduler: str | None = None, cache_dir: str | None = None,
                   rerun: bool = False, progress: bool = False) -> MonteCarloResult:
    """Run every (variant, method) pair and return the per-run summaries (module docstring).

    Args:
        variants: :class:`Variant` objects or dicts of their fields.
        methods: method names (each runs on every variant).
        jobs: local processes (1: this process; -1: one per core).
        scheduler: a Dask scheduler address ``tcp://host:port`` (overrides ``jobs``).
        cache_dir: a sweep cache folder (resumable: runs already there are read back);
            None: a temporary folder, nothing kept.
        rerun: recompute runs even when cached.
        progress: a progress bar on stderr.

    Raises:
        toolkit.core.exceptions.SweepError: the scheduler cannot be reached, a cache folder in
            use by another sweep, or bad keys.
    """
    vs = [v if isinstance(v, Variant) else Variant(**dict(v)) for v in variants]
    ms = list(methods)
    tasks, index = [], []
    for v in vs:
        for m in ms:
            tasks.append((task_key(v.key, m), _params(v, m)))
            index.append((v, m))
    where = f"dask {scheduler}" if scheduler else ("this process" if jobs == 1 else f"{jobs} local processes")
    t0 = time.perf_counter()
    if vs and ms and (scheduler or jobs != 1):
        _warm(vs, ms)  # workers on this machine (or sharing its cache folder) load, not compile
    if cache_dir is None:
        with tempfile.TemporaryDirectory(prefix="rcmkit-mc-") as tmp:
            rows = run_sweep(tasks, run_task, cache_dir=tmp, jobs=jobs, scheduler=scheduler,
                             rerun=True, progress=progress, desc="monte carlo")
    else:
        rows = run_sweep(tasks, run_task, cache_dir=cache_dir, jobs=jobs, scheduler=scheduler,
                         rerun=rerun, progress=progress, desc="monte carlo")
    out = [_row(v, m, r) for (v, m), r in zip(index, rows, strict=True)]
    return MonteCarloResult(out, time.perf_counter() - t0, where)
