"""Checks of plain input values (numbers, arrays of numbers, 3-vectors) and their rendering.

Shared by every layer that reads user values: the robot's tool frame and lock values, the
problem file's schema. Each check returns the value as floats or raises ``ValueError``
whose message reads after the name of the field at fault ("must be finite (no nan or
inf), got nan"); the caller prefixes the field and turns it into its own error type.

A *number* is an int or a float (numpy's included), never a boolean and never a string,
and it is finite: NaN, inf and an integer too large for a double are refused. Numbers in
messages are written plainly (:func:`format_number`: ``2.0``, never ``np.float64(2.0)``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: Longest rendering of an offending value in a message.
SHOW_CHARS = 40


def format_number(x: Any) -> str:
    """A number as a user writes it: ``2.0``, ``0.001``, ``1e+308``, ``3`` (no numpy type)."""
    if isinstance(x, (bool, np.bool_)):
        return "true" if x else "false"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    try:
        return repr(float(x))
    except (TypeError, ValueError, OverflowError):
        return str(x)


def describe_value(v: Any) -> str:
    """A short one-line rendering of an offending value (numbers plain, strings quoted)."""
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        s = "[" + ", ".join(describe_value(x) for x in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
    elif isinstance(v, (bool, np.bool_, int, float, np.integer, np.floating)):
        s = format_number(v)
    else:
        s = repr(str(v)) if isinstance(v, str) else repr(v)
    s = " ".join(s.split())
    return s if len(s) <= SHOW_CHARS else s[:SHOW_CHARS - 3] + "..."


def type_name(v: Any) -> str:
    """The kind of a value as a problem file's author knows it (a boolean, a string, ...)."""
    if isinstance(v, (bool, np.bool_)):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "an array"
    if isinstance(v, (int, np.integer)):
        return "an integer"
    if isinstance(v, (float, np.floating)):
        return "a number"
    return type(v).__name__


def is_number(v: Any) -> bool:
    """Whether ``v`` is an int or a float (numpy's too), not a boolean (finite or not)."""
    return (isinstance(v, (int, float, np.integer, np.floating))
            and not isinstance(v, (bool, np.bool_)))


def finite_number(v: Any, what: str = "a number") -> float:
    """``v`` as a float, checked to be a number (not a boolean or a string) and finite.

    Raises:
        ValueError: "must be {what}, got ..." or "must be finite ...".
    """
    if not is_number(v):
        raise ValueError(f"must be {what}, got {type_name(v)} {describe_value(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise ValueError("must be finite, got an integer too large for a float "
                         f"({describe_value(v)})") from None
    if not math.isfinite(x):
        raise ValueError(f"must be finite (no nan or inf), got {describe_value(v)}")
    return x


def finite_numbers(v: Any) -> list[float]:
    """``v`` as a list of floats: an array (list, tuple or 1-D ndarray) of finite numbers.

    Raises:
        ValueError: not an array, or "element i ..." naming the first bad element (from 0).
    """
    if isinstance(v, np.ndarray) and v.ndim == 1:
        v = v.tolist()
    if not isinstance(v, (list, tuple)):
        raise ValueError(f"must be an array of numbers, got {type_name(v)} {describe_value(v)}")
    out = []
    for i, x in enumerate(v):
        try:
            out.append(finite_number(x))
        except ValueError as e:
            raise ValueError(f"element {i} {e}") from None
    return out


def finite_xyz(v: Any) -> list[float]:
    """``v`` as 3 floats ``[x, y, z]``: an array of exactly 3 finite numbers.

    Raises:
        ValueError: not an array of numbers, a bad element, or not 3 of them.
    """
    out = finite_numbers(v)
    if len(out) != 3:
        raise ValueError(f"must be an array of 3 numbers [x, y, z], got {len(out)}")
    return out
