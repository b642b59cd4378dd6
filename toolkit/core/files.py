"""Files that rcmkit reads or names: content hashes, size checks and names safe for a file.

* :func:`file_sha256` hashes in chunks of :data:`HASH_CHUNK` bytes, so its memory stays
  constant whatever the file's size (a 20 GB sparse file costs one chunk, not 20 GB);
* :func:`check_file_size` refuses a file larger than a reader's limit before it is read;
* :func:`safe_file_name` reduces a name taken from an input (a robot's or a problem's) to
  letters, digits, ``-`` and ``_``, so a name such as ``../../x/evil`` or ``/etc/passwd``
  becomes one plain file name that stays in the folder it is joined to.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

#: Bytes read per step by :func:`file_sha256`.
HASH_CHUNK = 1 << 20

#: Longest name :func:`safe_file_name` returns (a file name's limit is 255 bytes).
MAX_NAME_CHARS = 100


def file_sha256(path: str | Path, max_bytes: int | None = None) -> str:
    """SHA-256 (hex) of a file's bytes, read in chunks of :data:`HASH_CHUNK` bytes.

    Args:
        path: the file.
        max_bytes: if given, a file larger than this is refused before any byte is read.

    Raises:
        OSError: the file cannot be read.
        ValueError: the file is larger than ``max_bytes`` (the message gives both sizes).
    """
    if max_bytes is not None:
        check_file_size(path, max_bytes)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def check_file_size(path: str | Path, max_bytes: int) -> int:
    """The size of ``path`` [bytes], checked to be at most ``max_bytes``.

    Raises:
        OSError: the file cannot be examined.
        ValueError: it is larger (the message gives both sizes in MiB).
    """
    size = Path(path).stat().st_size
    if size > max_bytes:
        raise ValueError(f"the file holds {size / 2**20:.1f} MiB, more than the "
                         f"{max_bytes / 2**20:.0f} MiB allowed")
    return size


def safe_file_name(name: str, default: str = "unnamed") -> str:
    """``name`` usable as one file name: letters, digits, ``-`` and ``_`` only.

    Every run of other characters (separators, dots, so ``..``, spaces, newlines) becomes
    one ``_``; leading and trailing ``_`` are dropped and the result is cut to
    :data:`MAX_NAME_CHARS`. The result is never empty (``default``), never absolute and
    never leaves the folder it is joined to.
    """
    out = re.sub(r"[^A-Za-z0-9_-]+", "_", str(name)).strip("_")
    return out[:MAX_NAME_CHARS] or default
