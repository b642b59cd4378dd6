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
import re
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
#: Infix of the temporary files of :func:`atomic_path`: ``.<name>.rcmkit-<pid>.<random><suffix>``.
TMP_INFIX = ".rcmkit-"


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (a process of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def stale_temporaries(folder: str | Path, recursive: bool = False) -> list[Path]:
    """Temporary files of :func:`atomic_path` in ``folder`` whose writing process is gone.

    A write killed by SIGKILL (or a power cut) leaves its ``.<name>.rcmkit-<pid>.*`` file;
    it belongs to nobody once ``pid`` is no longer running. Symbolic links are never listed.
    """
    d = Path(folder)
    pat = f".*{TMP_INFIX}*"
    found = d.rglob(pat) if recursive else d.glob(pat)
    out = []
    for p in found:
        m = re.search(re.escape(TMP_INFIX) + r"(\d+)\.", p.name)
        if m is None or p.is_symlink() or not p.is_file():
            continue
        if not pid_alive(int(m.group(1))):
            out.append(p)
    return out


def remove_stale_temporaries(folder: str | Path, recursive: bool = False) -> int:
    """Remove :func:`stale_temporaries` of ``folder``; returns how many were removed."""
    n = 0
    for p in stale_temporaries(folder, recursive):
        try:
            p.unlink()
            n += 1
        except OSError:
            pass
    return n


def refuse_link(path: str | Path, what: str = "output") -> None:
    """Refuse to write at ``path`` when it is a symbolic link (rcmkit never writes through one).

    Raises:
        UsageError: one line naming ``what``, the path and the link's target.
    """
    from toolkit.core.exceptions import UsageError

    p = Path(path)
    if p.is_symlink():
        try:
            target = os.readlink(p)
        except OSError:
            target = "?"
        raise UsageError(f"{what} {p} is a symbolic link (to {target}); rcmkit does not write "
                         "through links: give the real path")


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path``, renamed onto ``path`` when the block ends without error.

    For writers that want a file name (e.g. matplotlib's movie writers); the temporary
    name is ``.<name>.rcmkit-<pid>.<random><suffix>`` (``mkstemp``: created exclusively,
    never through a link). Parent folders are created; the result is mode 0644. On any
    exception (KeyboardInterrupt and SIGTERM too) the temporary file is removed and ``path``
    untouched; temporaries that killed writers left beside ``path`` are removed first
    (:func:`remove_stale_temporaries`).

    Raises:
        UsageError: ``path`` is a symbolic link (:func:`refuse_link`).
    """
    path = Path(path)
    refuse_link(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TMP_INFIX}{os.getpid()}.",
                               suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are shared files
        os.replace(tmp, path)  # replaces a link made meanwhile, never writes through it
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


def copy_file_atomic(src: str | Path, dst: str | Path) -> None:
    """Copy ``src`` to ``dst`` through :func:`atomic_write_bytes` (``dst`` never a link)."""
    with open(src, "rb") as f:
        data = f.read()
    atomic_write_bytes(dst, lambda out: out.write(data))


def check_output_file(path: str | Path | None, what: str = "--out") -> Path:
    """Validate a file the command will write, before anything is computed.

    Refused: an empty path, a symbolic link, a path that is a folder, a parent that is a
    file, and a place where the file cannot be created (a probe file cannot be made in the nearest existing
    parent: permissions, a read-only or virtual file system).

    Raises:
        UsageError: one line naming ``what`` and the path.
    """
    from toolkit.core.exceptions import UsageError

    if path is None or str(path).strip() == "":
        raise UsageError(f"{what} must name a file, got an empty path")
    p = Path(path)
    refuse_link(p, what)
    if p.is_dir():
        raise UsageError(f"{what} {p} is a directory; give a file name")
    problem = writable_parent(p)
    if problem is not None:
        raise UsageError(f"{what} {p}: {problem}")
    return p


def derived_path(out: str | Path, suffix: str) -> Path:
    """The file rcmkit writes beside ``out`` (the documented rule: ``out``'s stem + ``suffix``).

    A dynamic run's model is ``derived_path(--out, ".urdf")``: ``d/mine.npz`` -> ``d/mine.urdf``.
    The stem comes from the path the user gave; nothing from the problem or the model enters it.
    """
    p = Path(out)
    return p.with_name(p.stem + suffix)


def check_derived_file(path: str | Path, owner: str, signature: bytes) -> Path:
    """Validate a file rcmkit derives from an output path, before anything is computed.

    The same checks as :func:`check_output_file`, and an existing file is replaced only
    when it is one rcmkit wrote for the same purpose: its first 512 bytes contain
    ``signature`` (e.g. the header comment of the dynamic-regime model). Anything else
    there (a file of the user's, a link, a folder) is refused.

    Raises:
        UsageError: one line naming the file and the output it derives from.
    """
    from toolkit.core.exceptions import UsageError

    p = check_output_file(path, f"the file written beside {owner}:")
    if p.exists():
        if not p.is_file():
            raise UsageError(f"{p} (written beside {owner}) exists and is not a regular file")
        try:
            with open(p, "rb") as f:
                head = f.read(512)
        except OSError as e:
            raise UsageError(f"{p} (written beside {owner}) cannot be read ({e.strerror}); "
                             "remove it or choose another output name") from None
        if signature not in head:
            raise UsageError(f"{p} exists and was not written by rcmkit; a run with {owner} "
                             f"writes its model there: move it or choose another output name")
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
