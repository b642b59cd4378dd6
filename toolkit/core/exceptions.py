"""Every exception rcmkit raises on purpose: one root, specific subclasses that carry evidence.

Anything a user can get wrong (a problem file, a CLI argument, a method option, a run file)
raises a subclass of :class:`RcmkitError`, so through the Python API one ``except
RcmkitError`` catches every user mistake, and the CLI turns each into a one-line message
with exit code 2. Backend exceptions are re-raised ``from`` the original.
"""

from __future__ import annotations

import difflib


class RcmkitError(Exception):
    """Root of every exception raised by rcmkit on purpose."""


class UsageError(RcmkitError):
    """Bad command-line input."""


class RobotError(RcmkitError):
    """A robot description cannot be used (missing file, unknown frame, wrong joint count).

    ``key`` names the argument (a problem's ``[robot]`` key) at fault where there is one,
    e.g. ``"lock"``, ``"tool_axis"``, ``"flange_frame"``; else None.
    """

    def __init__(self, message: str, *, key: str | None = None):
        self.key = key
        super().__init__(message)


class ProblemError(RcmkitError, ValueError):
    """A problem file or a problem parameter is invalid.

    The message is one line naming the file, the field and what is allowed. It is also a
    ``ValueError``, so callers that caught the builtin keep working.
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


class OptionError(RcmkitError, TypeError, ValueError):
    """A method (or builder) was given an unknown or invalid option.

    Also a ``TypeError`` (unknown keyword, as Python reports it) and a ``ValueError``
    (invalid value), so callers that caught the builtins keep working.
    """


class UnknownMethodError(RcmkitError):
    """A method name is not registered; carries the valid names."""

    def __init__(self, name: str, valid: list[str]):
        self.name = name
        self.valid = valid
        close = difflib.get_close_matches(name, valid, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        super().__init__(f"unknown method '{name}'{hint}; available: {', '.join(valid)}")


class PluginError(RcmkitError):
    """A method plugin is broken, or a run-time registration is invalid.

    Broken: it cannot load, a name clashes, its factory raised or returned no Method. The
    message is one line naming the plugin (distribution, version, entry point).
    """


class SolverNotFound(RcmkitError):
    """A solver backend is not installed; the message carries the install hint."""


class NLPError(RcmkitError):
    """The offline nonlinear program could not be built or solved."""


class RunFileError(RcmkitError):
    """A run file cannot be read or used (missing, not a run file, malformed meta)."""


class AnimateError(RunFileError):
    """A run file cannot be animated (missing, not a run file, unknown robot, bad output)."""


class ExportError(RcmkitError):
    """Bad ``export-qps`` input (e.g. an output path that is a file)."""


class ReportError(RcmkitError):
    """A report cannot be written (missing figure, bad table)."""


class StudyError(RcmkitError):
    """Unknown study or a study that cannot start."""


class SweepError(RcmkitError):
    """A sweep cannot run: bad task keys, an unreachable Dask scheduler, a missing backend."""


class DynamicsError(RcmkitError):
    """The dynamic regime cannot run (no inertials, bad physics step, bad gain or disturbance)."""
