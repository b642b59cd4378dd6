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

from toolkit.core.exceptions import RunFileError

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


def check_output_file(path: str | Path | None, what: str = "--out") -> Path:
    """Validate a file the command will write, before anything is computed.

    Refused: an empty path, a path that is a folder, a parent that is a file, and a place
    where the file cannot be created (a probe file cannot be made in the nearest existing
    parent: permissions, a read-only or virtual file system).

    Raises:
        UsageError: one line naming ``what`` and the path.
    """
    from toolkit.core.exceptions import UsageError

    if path is None or str(path).strip() == "":
        raise UsageError(f"{what} must name a file, got an empty path")
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{what} {p} is a directory; give a file name")
    problem = writable_parent(p)
    if problem is not None:
        raise UsageError(f"{what} {p}: {problem}")
    return p


def writable_parent(path: Path) -> str | None:
    """Why nothing can be created at ``path`` (None: something can), probed for real.

    The nearest existing parent must be a folder in which a probe folder can be made and
    removed (permission bits say nothing for root or on a read-only mount).
    """
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is a file, not a directory"
    try:
        os.rmdir(tempfile.mkdtemp(dir=parent, prefix=".rcmkit-probe-"))
    except OSError as e:
        return f"cannot write in {parent} ({e.strerror})"
    return None


# ---------------------------------------------------------------------------- time series
def json_default(o: Any) -> Any:
    """``json.dumps`` default for run meta: arrays as lists, numpy scalars as numbers, else str."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


#: Key under which :func:`dumps` lists the fields whose number does not exist (NaN/inf).
NON_FINITE_KEY = "non_finite_fields"


def json_safe(obj: Any, where: str = "", found: list[str] | None = None) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf) replaced by None (JSON ``null``).

    Arrays become lists and numpy scalars numbers; ``found`` collects the dotted paths of the
    replaced figures (``summary.manipulability_mean``, ``rows.2.kkt_residual_max``).
    """
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, (np.floating, np.integer, np.bool_)):
        obj = obj.item()
    if isinstance(obj, float):
        if obj != obj or obj in (float("inf"), float("-inf")):
            if found is not None:
                found.append(where or "value")
            return None
        return obj
    if isinstance(obj, dict):
        return {k: json_safe(v, f"{where}.{k}" if where else str(k), found) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, f"{where}.{i}" if where else str(i), found) for i, v in enumerate(obj)]
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """Strictly valid JSON of ``obj`` (every writer and ``--json`` printer uses it).

    Non-finite numbers become ``null`` (:func:`json_safe`); when ``obj`` is a dict and some
    were replaced, it gains :data:`NON_FINITE_KEY`, the list of their dotted paths (the
    flag that says the figure does not exist). Anything else that JSON lacks goes through
    :func:`json_default`. ``allow_nan=False``: a NaN that slipped through would raise.
    """
    found: list[str] = []
    clean = json_safe(obj, "", found)
    if found and isinstance(clean, dict):
        clean = {**clean, NON_FINITE_KEY: found}
    kwargs.setdefault("default", json_default)
    return json.dumps(clean, allow_nan=False, **kwargs)


def save_series(path: str | Path, series: dict[str, Any], meta: dict, summary: dict | None = None) -> None:
    """Save a time series (dict of arrays) with ``meta`` (and ``summary``) as JSON strings."""
    arrays: dict[str, Any] = {k: np.asarray(v) for k, v in series.items()}
    arrays["meta"] = np.asarray(dumps(meta))
    if summary is not None:
        arrays["summary"] = np.asarray(dumps(summary))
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
    if not isinstance(meta["robot"], (str, dict)):
        raise error(f"{name}: malformed meta: robot must be a robot record (a table) or a name, "
                    f"got {type(meta['robot']).__name__}")
    tool = meta["tool_length"]
    if isinstance(tool, bool) or not isinstance(tool, (int, float)) or not 0 < tool < float("inf"):
        raise error(f"{name}: malformed meta: tool_length must be a positive number of metres, "
                    f"got {tool!r}"[:200])
    if not isinstance(meta.get("problem") or {}, dict):
        raise error(f"{name}: malformed meta: problem must be a table")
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
