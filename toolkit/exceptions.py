"""Exceptions of rcmkit: one root, specific subclasses that carry evidence."""

from __future__ import annotations


class RcmkitError(Exception):
    """Root of every exception raised by rcmkit on purpose."""


class RobotError(RcmkitError):
    """A robot description cannot be used (missing file, unknown frame, wrong joint count)."""


class ProblemError(RcmkitError):
    """A problem file or a problem parameter is invalid.

    The message is one line naming the file, the field and what is allowed.
    """

    def __init__(self, message: str, *, path: str | None = None, field: str | None = None):
        self.path = path
        self.field = field
        prefix = ""
        if path is not None:
            prefix += f"{path}: "
        if field is not None:
            prefix += f"{field}: "
        super().__init__(prefix + message)


class UnknownMethodError(RcmkitError):
    """A method name is not registered; carries the valid names."""

    def __init__(self, name: str, valid: list[str]):
        self.name = name
        self.valid = valid
        import difflib

        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        super().__init__(f"unknown method '{name}'{hint}; available: {', '.join(valid)}")


class SolverNotFound(RcmkitError):
    """A solver backend is not installed; the message carries the install hint."""


class NLPError(RcmkitError):
    """The offline nonlinear program could not be built or solved."""
