"""The files of a sweep's cache folder: its lock, and the checksums of the files tasks write.

* :func:`cache_lock`: the exclusive ``fcntl`` lock on ``cache_dir/.lock``, opened without
  following links (a link there is refused and its target left untouched), with the
  holder's pid in it; with the lock held, temporaries that killed writers left anywhere
  under the folder are removed.
* :func:`_artefacts` / :func:`_artefact_problem`: size and SHA-256 of the time series file
  a task wrote (``params["series_path"]``), stored in its row and checked when the row is
  read back, so a missing, truncated or changed file makes the row recompute.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from toolkit.core.exceptions import SweepError


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split())
    return f"{type(e).__name__}: {msg}"[:500]


#: Task params naming a file the task writes (its time series): checked with its row.
ARTEFACT_PARAMS = ("series_path",)


def _file_digest(path: Path) -> dict[str, Any]:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"sha256": h.hexdigest(), "size": path.stat().st_size}


def _artefacts(params: dict) -> dict[str, dict[str, Any]]:
    """Size and SHA-256 of each file the task's params say it wrote (that exists)."""
    out = {}
    for k in ARTEFACT_PARAMS:
        v = params.get(k)
        if isinstance(v, str) and v and Path(v).is_file():
            out[k] = _file_digest(Path(v))
    return out


def _artefact_problem(rec: dict) -> str | None:
    """Why a record's files are unusable (None if fine): missing, truncated, changed.

    A record that stored the files' checksums is held to them; an older one without them
    gets the archive's own check (every member's CRC, :meth:`zipfile.ZipFile.testzip`).
    """
    params = rec.get("params") if isinstance(rec.get("params"), dict) else {}
    stored = rec.get("artefacts") if isinstance(rec.get("artefacts"), dict) else {}
    for k in ARTEFACT_PARAMS:
        v = params.get(k)
        if not isinstance(v, str) or not v:
            continue
        p = Path(v)
        if not p.is_file():
            return f"its {k} {p} is missing"
        try:
            if k in stored:
                if _file_digest(p) != stored[k]:
                    return f"its {k} {p} does not match its checksum (truncated or changed)"
            else:
                import zipfile

                with zipfile.ZipFile(p) as z:
                    bad = z.testzip()
                if bad is not None:
                    return f"its {k} {p} is corrupt (member {bad})"
        except Exception as e:  # noqa: BLE001 - OSError, BadZipFile, ...: not a usable file
            return f"its {k} {p} is unreadable ({_one_line(e)})"
    return None


def _open_lock(lock: Path) -> int:
    """Open (create) the lock file without following a link; its descriptor.

    Raises:
        SweepError: ``lock`` is a symbolic link or not a regular file (nothing is written to
            it, nor to what it points at).
    """
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(lock, flags, 0o644)
    except OSError as e:
        if lock.is_symlink():
            raise SweepError(f"{lock} is a symbolic link; rcmkit does not write through links: "
                             "remove it") from None
        raise SweepError(f"cannot open the lock file {lock} ({e.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise SweepError(f"{lock} is not a regular file; remove it")
    return fd


@contextlib.contextmanager
def cache_lock(cache_dir: Path) -> Iterator[None]:
    """Hold the exclusive lock of ``cache_dir`` for one sweep; clean stale temporaries.

    The lock file ``cache_dir/.lock`` is opened without following links (a link there is
    refused, its target untouched) and holds the holder's pid. With the lock held, the
    temporary files that killed writers left anywhere under ``cache_dir`` (the series
    folder included) are removed.

    Raises:
        SweepError: another sweep holds the lock (its pid is in the message), or the lock
            file is a link or not a regular file.
    """
    if cache_dir.is_symlink():
        raise SweepError(f"the cache folder {cache_dir} is a symbolic link; rcmkit does not "
                         "write through links: give the real folder")
    fd = _open_lock(cache_dir / ".lock")
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise SweepError(f"another rcmkit sweep (pid {holder}) is using {cache_dir}; wait for "
                             "it to finish or give another cache folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        for root, _dirs, files in os.walk(cache_dir):  # links to folders are not followed
            for name in files:  # left by an atomic write that was killed
                tmp = Path(root) / name
                if name.startswith(".") and name.endswith(".tmp") and not tmp.is_symlink():
                    with contextlib.suppress(OSError):
                        tmp.unlink()
        yield
    finally:
        os.close(fd)  # releases the lock
