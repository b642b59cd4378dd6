"""The samples file of a recorded tip path: its two formats, its checks and its size limits.

Formats: CSV (``.csv``: UTF-8 text, ``#`` comment lines and blank lines allowed, a header
row ``t,x,y,z`` in any column order, other columns ignored) and NPZ (``.npz``: arrays ``t``
(n,) and either ``xyz`` (n, 3) or ``x``, ``y``, ``z`` (n,); no pickled objects). Every
value must be finite and time strictly increasing. A place in the file is named as its
user sees it: a CSV **line** counted from 1 like an editor (comments and header included),
an NPZ **index** counted from 0 like numpy (``t[5]``).

Size limits (past one, the file is refused with one line before it is read further):

* :data:`MAX_FILE_BYTES` = 64 MiB on disk, checked before a byte is read or hashed: a
  CSV of :data:`MAX_SAMPLES` rows of t,x,y,z takes about 10 MB, so this leaves room for
  wide rows and comments while refusing a 4 GB or a sparse 20 GB file at once;
* :data:`MAX_SAMPLES` = 100 000 samples (100 s at 1 kHz): the cubic fit through every
  sample (:func:`toolkit.model.trajectories.fit_spline`) grows with the square of the
  count (its measured times are in docs/DESIGN.md §3); a CSV is refused at its row past the
  limit, an NPZ by its arrays' headers;
* :data:`MAX_LINE_CHARS` = 131 072 characters per CSV line (the ``csv`` module's own field
  limit; a row of four numbers needs under 100);
* an NPZ member is checked by its zip header (uncompressed size at most
  :data:`MAX_FILE_BYTES`) and its ``.npy`` header (a 1-D or 2-D integer or float array of
  at most :data:`MAX_SAMPLES` rows) before it is decompressed, so a zip bomb (a few MB that
  inflate to GB) is refused without inflating it.
"""

from __future__ import annotations

import csv
import math
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from toolkit.core.exceptions import ProblemError
from toolkit.core.files import check_file_size
from toolkit.core.values import describe_value, format_number

#: Fewest samples of a recorded path (a cubic needs four).
MIN_SAMPLES = 4

#: Most samples of a recorded path (see the module docstring).
MAX_SAMPLES = 100_000

#: Largest samples file on disk, and largest uncompressed NPZ member [bytes].
MAX_FILE_BYTES = 64 * 2**20

#: Longest CSV line [characters] (the ``csv`` module's default field limit).
MAX_LINE_CHARS = 131_072

#: The columns a samples file must hold.
COLUMNS = ("t", "x", "y", "z")


def _bad(file: Path, cause: str, where: str | None, fld: str = "trajectory.file") -> ProblemError:
    return ProblemError(f"{file}: {cause}", path=where, field=fld)


def read_samples(file: str | Path, where: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The samples of a recorded path: times (n,) [s] and positions (n, 3) (file units).

    Checked: the file exists and is within the size limits, its format (module docstring),
    the columns, every value finite (the message names the column and the line or index),
    :data:`MIN_SAMPLES` to :data:`MAX_SAMPLES` samples, time strictly increasing.

    Args:
        file: the data file.
        where: the problem file, for the error messages.

    Raises:
        ProblemError: one line naming the problem file, ``trajectory.file``, the data file
            and the cause.
    """
    file = Path(file)
    if not file.is_file():
        raise _bad(file, "no such file (a relative path is relative to the problem file)", where)
    suffix = file.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise _bad(file, f"unknown format '{suffix}'; allowed: .csv (header t,x,y,z), "
                   ".npz (arrays t and xyz, or t, x, y, z)", where)
    try:
        check_file_size(file, MAX_FILE_BYTES)
    except ValueError as e:
        raise _bad(file, f"{e} for a samples file (at most {MAX_SAMPLES} samples)", where) from None
    except OSError as e:
        raise _bad(file, f"cannot read the file ({e.strerror or e})", where) from None
    try:
        if suffix == ".csv":
            t, xyz, place = _read_csv(file, where)
        else:
            t, xyz, place = _read_npz(file, where)
    except OSError as e:
        raise _bad(file, f"cannot read the file ({e.strerror or e})", where) from None
    except MemoryError:
        raise _bad(file, "not enough memory to read the samples", where) from None
    if t.size < MIN_SAMPLES:
        raise _bad(file, f"{t.size} samples; a cubic spline needs at least {MIN_SAMPLES}", where)
    values = np.column_stack([t, xyz])  # (n, 4) in COLUMNS order
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])  # the first sample, then its first column
        raise _bad(file, f"column {COLUMNS[j]} is not finite ({format_number(values[i, j])}) "
                   f"at {place(i, j)}", where)
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise _bad(file, f"time must be strictly increasing; {place(i, 0)} has t = "
                   f"{format_number(t[i])} after t = {format_number(t[i - 1])} at "
                   f"{place(i - 1, 0)}", where)
    return t, xyz


def _too_many(file: Path, where: str | None) -> ProblemError:
    return _bad(file, f"more than {MAX_SAMPLES} samples; a recorded path holds at most "
                f"{MAX_SAMPLES} (the cubic fit's time grows with the square of the count): "
                "resample it", where)


def _read_csv(file: Path, where: str | None
              ) -> tuple[np.ndarray, np.ndarray, Callable[[int, int], str]]:
    """A CSV's samples, and the place (``line N``) of sample i for the messages."""
    header: list[str] | None = None
    cols: list[int] = []
    values: list[list[float]] = []
    lines: list[int] = []
    with file.open("rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            if len(raw) > MAX_LINE_CHARS:
                raise _bad(file, f"line {lineno} is longer than {MAX_LINE_CHARS} characters; "
                           "a row holds the numbers t,x,y,z", where)
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise _bad(file, f"line {lineno} is not UTF-8 text (byte {e.start + 1} of the "
                           "line); a samples file is a CSV text file or an .npz", where) from None
            if "\0" in line:
                raise _bad(file, f"line {lineno} holds a NUL byte: a binary file, not a CSV "
                           "text file", where)
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                row = next(csv.reader([line]))
            except csv.Error as e:
                raise _bad(file, f"line {lineno} is not a CSV row ({e})", where) from None
            if header is None:
                header = [c.strip().lower() for c in row]
                missing = [c for c in COLUMNS if c not in header]
                if missing:
                    raise _bad(file, f"header {describe_value(','.join(header))} lacks "
                               f"column(s) {', '.join(missing)}; expected t,x,y,z", where)
                cols = [header.index(c) for c in COLUMNS]
                continue
            if len(values) >= MAX_SAMPLES:
                raise _too_many(file, where)
            try:
                values.append([float(row[j]) for j in cols])
            except (ValueError, IndexError):
                raise _bad(file, f"line {lineno} is not four numbers t,x,y,z: "
                           f"{describe_value(','.join(row))}", where) from None
            lines.append(lineno)
    if header is None:
        raise _bad(file, "empty; expected a header row t,x,y,z and one row per sample", where)
    data = np.array(values, dtype=float).reshape(-1, 4)
    return data[:, 0], data[:, 1:], lambda i, j: f"line {lines[i]}"


def _npy_header(f: IO[bytes]) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of a ``.npy`` stream from its header (the data is not read)."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f".npy format version {version} is not supported")
    return tuple(int(s) for s in shape), np.dtype(dtype)


def _read_npz(file: Path, where: str | None
              ) -> tuple[np.ndarray, np.ndarray, Callable[[int, int], str]]:
    """An NPZ's samples (each member checked by its headers first), and the place of sample i."""
    try:
        with zipfile.ZipFile(file) as zf:
            members = {n[:-4] if n.endswith(".npy") else n: n for n in zf.namelist()}
            if "t" not in members:
                raise _bad(file, f"no array 't'; has: {', '.join(members) or 'none'}", where)
            names = ["t", "xyz"] if "xyz" in members else ["t", "x", "y", "z"]
            if not all(k in members for k in names):
                raise _bad(file, f"needs 'xyz' (n, 3) or 'x', 'y', 'z' besides 't'; has: "
                           f"{', '.join(members)}", where)
            arrays: dict[str, Any] = {}
            for k in names:
                info = zf.getinfo(members[k])
                if info.file_size > MAX_FILE_BYTES:
                    raise _bad(file, f"array '{k}' inflates to {info.file_size / 2**20:.0f} MiB, "
                               f"more than the {MAX_FILE_BYTES / 2**20:.0f} MiB allowed", where)
                with zf.open(info) as f:
                    shape, dtype = _npy_header(f)
                    if not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
                        raise _bad(file, f"array '{k}' holds {dtype}; t and xyz must be integer "
                                   "or float arrays", where)
                    if len(shape) > 2 or (shape and shape[0] > MAX_SAMPLES):
                        if shape and shape[0] > MAX_SAMPLES:
                            raise _too_many(file, where)
                        raise _bad(file, f"array '{k}' has shape {shape}; expected (n,) or (n, 3)",
                                   where)
                    if math.prod(shape) * dtype.itemsize > MAX_FILE_BYTES:
                        raise _bad(file, f"array '{k}' has shape {shape}, more than "
                                   f"{MAX_FILE_BYTES / 2**20:.0f} MiB", where)
                with zf.open(info) as f:
                    arrays[k] = np.lib.format.read_array(f, allow_pickle=False)
    except ProblemError:
        raise
    except (ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as e:
        raise _bad(file, f"not a readable .npz ({describe_value(str(e))[1:-1]})", where) from None
    t = arrays["t"]
    if "xyz" in arrays:
        xyz = arrays["xyz"]
    else:
        try:
            xyz = np.stack([arrays[k] for k in "xyz"], axis=-1)
        except ValueError:
            raise _bad(file, "arrays x, y, z differ in shape", where) from None
    if t.ndim != 1 or xyz.shape != (t.size, 3):
        raise _bad(file, f"t must be (n,) and xyz (n, 3); got t {t.shape}, xyz {xyz.shape}", where)

    def place(i: int, j: int) -> str:
        if j == 0:
            return f"index {i} (t[{i}])"
        return f"index {i} (xyz[{i}, {j - 1}])" if "xyz" in arrays else f"index {i} ({'xyz'[j - 1]}[{i}])"

    return t.astype(float), xyz.astype(float), place
