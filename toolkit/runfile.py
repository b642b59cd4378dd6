"""Run files: the one atomic write, and the ``.npz`` time series that runs and references are saved as.

A run file (``rcmkit run --out``, ``rcmkit reference --out``) is an ``.npz`` archive of the
time series arrays plus two JSON strings: ``meta`` (robot, tool length, problem, method,
versions, ...) and, when given, ``summary``. Every file rcmkit writes goes through
:func:`atomic_path` (a temporary file beside the target, renamed onto it at the end), so
an interrupted write leaves the previous file or nothing, never a partial one.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.exceptions import RunFileError

#: Arrays every run file holds (and an animation draws): times, states, tips, trocar point.
RUN_KEYS = ("t", "q", "tip", "tip_des", "rcm_point")


# ---------------------------------------------------------------------------- atomic write
@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path``, renamed onto ``path`` when the block ends without error.

    For writers that want a file name (e.g. matplotlib's movie writers); the temporary
    name ends with ``suffix``. Parent folders are created; the result is mode 0644. On any
    exception (KeyboardInterrupt too) the temporary file is removed and ``path`` untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are shared files
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_bytes(path: str | Path, write: Callable[[Any], None], suffix: str = "") -> None:
    """Write a file atomically: ``write(fileobj)`` into a temporary file (fsynced), then rename."""
    with atomic_path(path, suffix=suffix + ".tmp") as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


# ---------------------------------------------------------------------------- time series
def json_default(o: Any) -> Any:
    """``json.dumps`` default for run meta: arrays as lists, numpy scalars as numbers, else str."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def save_series(path: str | Path, series: dict[str, Any], meta: dict, summary: dict | None = None) -> None:
    """Save a time series (dict of arrays) with ``meta`` (and ``summary``) as JSON strings."""
    arrays: dict[str, Any] = {k: np.asarray(v) for k, v in series.items()}
    arrays["meta"] = np.asarray(json.dumps(meta, default=json_default))
    if summary is not None:
        arrays["summary"] = np.asarray(json.dumps(summary, default=json_default))
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))


def load_series(path: str | Path) -> tuple[dict[str, np.ndarray], dict, dict | None]:
    """Load a run (or reference) file: (series, meta, summary or None)."""
    with np.load(path, allow_pickle=False) as d:
        series = {k: d[k] for k in d.files if k not in ("meta", "summary")}
        meta = json.loads(str(d["meta"])) if "meta" in d.files else {}
        summary = json.loads(str(d["summary"])) if "summary" in d.files else None
    return series, meta, summary


# ---------------------------------------------------------------------------- checked run files
def check_run(series: dict[str, np.ndarray], meta: dict, name: str = "run",
              error: type[RunFileError] = RunFileError) -> None:
    """Check that a series and its meta form a run: :data:`RUN_KEYS`, shapes, finite values.

    Args:
        series: the time series.
        meta: the run's meta (must name ``robot`` and ``tool_length``).
        name: what to call the run in messages (e.g. its path).
        error: the :class:`RunFileError` subclass to raise (e.g. ``AnimateError``).

    Raises:
        RunFileError: (``error``) a key is missing, a shape is wrong or a value is not finite.
    """
    missing = [k for k in RUN_KEYS if k not in series]
    if missing:
        raise error(f"{name}: not a run file, it lacks {', '.join(missing)} "
                    f"(has {', '.join(sorted(series)) or 'nothing'})")
    if not isinstance(meta, dict) or "tool_length" not in meta or "robot" not in meta:
        raise error(f"{name}: not a run file, its meta lacks robot and tool_length")
    q = np.asarray(series["q"])
    n = q.shape[0] if q.ndim == 2 else -1
    shapes = {"t": (n,), "tip": (n, 3), "tip_des": (n, 3), "rcm_point": (3,)}
    if q.ndim != 2 or n < 1:
        raise error(f"{name}: q must be a (states, joints) array, got shape {q.shape}")
    for k, shape in shapes.items():
        if np.shape(series[k]) != shape:
            raise error(f"{name}: {k} has shape {np.shape(series[k])}, expected {shape}")
    for k in RUN_KEYS:
        if not np.all(np.isfinite(np.asarray(series[k], dtype=float))):
            raise error(f"{name}: {k} contains NaN or inf")


def load_run(path: str | Path,
             error: type[RunFileError] = RunFileError) -> tuple[dict[str, np.ndarray], dict]:
    """Load and check a run file (:func:`check_run`): (series, meta).

    Args:
        path: an ``.npz`` written by ``rcmkit run --out``.
        error: the :class:`RunFileError` subclass to raise.

    Raises:
        RunFileError: (``error``) missing file, not a run file, missing or inconsistent arrays.
    """
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: no such run file")
    try:
        series, meta, _ = load_series(p)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        first = " ".join(str(e).split())[:120]
        raise error(f"{p}: not a run file (.npz written by rcmkit run --out): {first}") from None
    check_run(series, meta, str(p), error)
    return series, meta
