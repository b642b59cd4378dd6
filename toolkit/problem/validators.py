"""Value validators of a problem file: each TOML value type, and the one-line error.

The schema (:mod:`toolkit.problem.schema`) types every key by one of the ``Annotated``
types below; each runs its check before pydantic sees the value, so a problem file's
numbers are TOML ints or floats (never booleans or strings), finite (NaN and inf are
refused), and arrays have the length their meaning needs. The numeric checks are
:mod:`toolkit.core.values`' (shared with the robot's tool frame); the TOML-only ones
(strings, integers, booleans, seeds, 3x3 matrices) are here, and so are the helpers every
problem module words its errors with: :func:`problem_error` (one line, naming the file
and the field) and :func:`did_you_mean` (the nearest valid name).
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from typing import Annotated, Any

import numpy as np
from pydantic import BeforeValidator

from toolkit.core.exceptions import ProblemError
from toolkit.core.values import describe_value, finite_number, finite_numbers, finite_xyz, type_name


def problem_error(message: str, path: str | None, fld: str | None = None) -> ProblemError:
    """A one-line :class:`ProblemError` (newlines in the message are flattened)."""
    return ProblemError(" ".join(str(message).split()), path=path, field=fld)


def did_you_mean(key: str, valid: Sequence[str]) -> str:
    """``"did you mean 'x'? "`` for the valid name nearest to ``key``, else ``""``."""
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f"did you mean '{close[0]}'? " if close else ""


def number_or_xyz(v: Any) -> float | list[float]:
    """One finite number, or an array of 3 (a per-axis value such as a sinusoid's period)."""
    if isinstance(v, list):
        return finite_xyz(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"must be a number or an array of 3 numbers, got {type_name(v)} "
                         f"{describe_value(v)}")
    return finite_number(v)


def matrix_3x3(v: Any) -> list[list[float]]:
    """A 3x3 matrix given as 3 rows of 3 finite numbers."""
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(r, list) for r in v):
        raise ValueError("must be a 3x3 matrix given as 3 rows [[r11, r12, r13], [...], [...]], "
                         f"got {type_name(v)} {describe_value(v)}")
    rows = []
    for i, r in enumerate(v):
        try:
            rows.append(finite_xyz(r))
        except ValueError as e:
            raise ValueError(f"row {i} {e}") from None
    return rows


def toml_string(v: Any) -> str:
    """A TOML string."""
    if not isinstance(v, str):
        raise ValueError(f"must be a string, got {type_name(v)} {describe_value(v)}")
    return v


def toml_integer(v: Any) -> int:
    """A TOML integer (not a boolean, not a float)."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"must be an integer, got {type_name(v)} {describe_value(v)}")
    return v


def toml_boolean(v: Any) -> bool:
    """A TOML boolean (``true`` or ``false``)."""
    if not isinstance(v, bool):
        raise ValueError(f"must be true or false, got {type_name(v)} {describe_value(v)}")
    return v


def random_seed(v: Any) -> int:
    """A seed of numpy's generator: an integer in [0, 2^63)."""
    n = toml_integer(v)
    if not 0 <= n < 2**63:
        raise ValueError(f"must be an integer in [0, 2^63), got {describe_value(v)}")
    return n


def per_joint_values(v: Any, n: int, path: str | None, fld: str) -> np.ndarray:
    """An array of ``n`` finite numbers, one per joint (the arm's n is known only here).

    Raises:
        ProblemError: another length, or a value that is not finite.
    """
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise problem_error(f"must be an array of {n} numbers (one per joint), got {a.size}",
                            path, fld)
    if not np.all(np.isfinite(a)):
        raise problem_error("must be finite (no nan or inf)", path, fld)
    return a


FiniteNumber = Annotated[float, BeforeValidator(finite_number)]
FiniteNumbers = Annotated[list[float], BeforeValidator(finite_numbers)]
XYZ = Annotated[list[float], BeforeValidator(finite_xyz)]
NumberOrXYZ = Annotated[Any, BeforeValidator(number_or_xyz)]
Matrix3x3 = Annotated[list[list[float]], BeforeValidator(matrix_3x3)]
String = Annotated[str, BeforeValidator(toml_string)]
Integer = Annotated[int, BeforeValidator(toml_integer)]
Boolean = Annotated[bool, BeforeValidator(toml_boolean)]
Seed = Annotated[int, BeforeValidator(random_seed)]
