"""Run several online methods on the identical problem and tabulate their run summaries.

:func:`compare` runs every available method (or the subset) and returns one row per
method with the DESIGN §5 summary fields; :func:`format_table` and :func:`write_csv` turn
the rows into text and CSV (``rcmkit compare PROBLEM [--methods a,b] [--duration S]
[--csv FILE] [--json]`` prints the table and writes ``compare_<problem>.csv`` by default).
A method that is unknown, not installed or fails gets a row with its status and the error
message; the comparison itself never crashes on one method.
"""

from __future__ import annotations

import csv
import json
import time
import traceback
from pathlib import Path
from typing import Any

from toolkit.core.exceptions import RcmkitError, SolverNotFound, UnknownMethodError
from toolkit.problem import Problem

COLUMNS = (
    "method", "run_status", "ticks", "tracking_error_max_m", "tracking_error_rms_m",
    "tracking_error_max_after_1s_m", "rcm_error_max_m", "rcm_error_rms_m",
    "rcm_error_max_after_1s_m", "manipulability_mean", "manipulability_min",
    "joint_limit_violation_max_rad", "velocity_limit_violation_max_rad_s", "kkt_residual_max",
    "tick_us_median", "tick_us_p99", "status_counts", "wall_s", "error",
)
SHORT = {
    "tracking_error_max_m": "track max [m]", "tracking_error_rms_m": "track rms [m]",
    "tracking_error_max_after_1s_m": "track max >1s", "rcm_error_max_m": "rcm max [m]",
    "rcm_error_rms_m": "rcm rms [m]", "rcm_error_max_after_1s_m": "rcm max >1s",
    "manipulability_mean": "mu mean", "manipulability_min": "mu min",
    "joint_limit_violation_max_rad": "q viol [rad]",
    "velocity_limit_violation_max_rad_s": "qd viol [rad/s]", "kkt_residual_max": "kkt max",
    "tick_us_median": "tick med [us]", "tick_us_p99": "tick p99 [us]",
    "status_counts": "statuses", "run_status": "run", "wall_s": "wall [s]",
}


def compare(problem: Problem, methods: list[str] | None = None,
            options: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Run each method on ``problem`` and return one row (dict) per method.

    Args:
        problem: the scenario (identical for every method).
        methods: method names; default every available method.
        options: per-method options passed to the factory.

    Returns:
        Rows with the run summary fields plus ``run_status`` (``ok``, ``unknown``,
        ``not_installed`` or ``failed``: the method raised, or it ran but failed its ticks,
        :mod:`toolkit.methods.outcome`), ``wall_s`` and ``error`` (message or None).
    """
    from toolkit.methods.registry import available_methods, make_method
    from toolkit.sim.loop import run

    names = available_methods() if methods is None else list(methods)
    rows: list[dict[str, Any]] = []
    for name in names:
        row: dict[str, Any] = {"problem": problem.name, "method": name, "error": None}
        t0 = time.perf_counter()
        try:
            m = make_method(name, problem, **(options or {}).get(name, {}))
            res = run(problem, m)
            row.update(res.summary)
            if res.summary.get("method_failed"):  # ran, but the method failed its ticks
                row.update(run_status="failed", error=res.summary.get("failure"))
            else:
                row["run_status"] = "ok"
        except UnknownMethodError as e:
            row.update(run_status="unknown", error=str(e))
        except SolverNotFound as e:
            row.update(run_status="not_installed", error=str(e))
        except RcmkitError as e:
            row.update(run_status="failed", error=str(e))
        except Exception as e:  # noqa: BLE001 - one method's fault never stops the comparison
            tb = traceback.format_exc(limit=2).strip().splitlines()[-1]
            row.update(run_status="failed", error=f"{type(e).__name__}: {e} ({tb})")
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
    return rows


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3e}" if (v != 0 and (abs(v) < 1e-2 or abs(v) >= 1e4)) else f"{v:.4g}"
    if isinstance(v, dict):
        return ",".join(f"{k}:{n}" for k, n in v.items())
    return str(v)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a text table (tabulate when installed, plain columns otherwise)."""
    cols = [c for c in COLUMNS if c not in ("error",)]
    headers = [SHORT.get(c, c) for c in cols]
    body = [[_fmt(r.get(c)) for c in cols] for r in rows]
    try:
        from tabulate import tabulate

        text = tabulate(body, headers=headers, tablefmt="simple")
    except ImportError:  # pragma: no cover - tabulate is a dependency
        widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(headers)]
        lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))]
        lines += ["  ".join(x.ljust(w) for x, w in zip(b, widths, strict=True)) for b in body]
        text = "\n".join(lines)
    errs = [f"  {r['method']}: {r['error']}" for r in rows if r.get("error")]
    if errs:
        text += "\nerrors:\n" + "\n".join(errs)
    return text


def write_csv(rows: list[dict[str, Any]], path: str | Path) -> None:
    """Write the rows as CSV (columns: problem then :data:`COLUMNS`, then any others)."""
    from toolkit.core.runfile import atomic_write_bytes

    keys = ["problem", *COLUMNS]
    for r in rows:
        keys += [k for k in r if k not in keys]

    def _write(f: Any) -> None:
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (json.dumps(v) if isinstance(v, dict) else v) for k, v in r.items()})
        f.write(buf.getvalue().encode())

    atomic_write_bytes(path, _write)
