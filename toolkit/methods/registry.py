"""Registry of online methods: the built-in families, installed plugins, run-time registrations.

Three sources, one :class:`MethodRegistry`:

* **built-in families**: each module of :data:`FAMILIES` defines ``methods() -> dict[str,
  factory]`` with ``factory(problem, **options) -> Method``. A family whose backend is
  missing is skipped (import guarded), and asking for one of its names raises
  :class:`SolverNotFound` with the ``pip install`` hint.
* **plugins**: entry points of the group ``rcmkit.methods`` (:data:`ENTRY_POINT_GROUP`) of
  any installed distribution. An entry point's object is either a factory (the method
  takes the entry point's name) or a family (a module, or an object, with ``methods()``).
* **run time**: :func:`register_method` (scripts, notebooks; this process only).

Plugins are imported **lazily and in isolation**: only when a name that no built-in has is
asked for, or every method is listed (``rcmkit list``, ``compare`` without ``--methods``);
a plugin's output at import goes to stderr and its ``sys.exit`` is a failure of that plugin
(:func:`_isolated`), so neither changes the exit code or stdout of a command. A broken
plugin (its import fails or exits, its ``methods()`` raises or returns no dict, a name
clashes with a built-in or an earlier plugin) does not break the others: it is kept as a
:class:`PluginFailure`, shown by ``rcmkit list`` (on stderr) and raised by
:func:`make_method` only when that plugin's method is asked for. The contract a method
answers is written down in ``docs/METHODS.md``.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata as md
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from toolkit.core.exceptions import PluginError, SolverNotFound, UnknownMethodError
from toolkit.methods.base import CommandKind, Method, Status, TickSolution
from toolkit.problem import Problem

__all__ = ["ENTRY_POINT_GROUP", "FAMILIES", "Method", "MethodEntry", "MethodRegistry",
           "PluginFailure", "REGISTRY", "Status", "TickSolution", "available_methods",
           "make_method", "register_method", "registry"]

#: Family modules, in the order `rcmkit list` shows them.
FAMILIES = (
    "toolkit.methods.neural.vprnn",
    "toolkit.methods.neural.baselines",
    "toolkit.methods.neural.rnn_jin",
    "toolkit.methods.nullspace",
    "toolkit.methods.qp.proxqp_warm",
    "toolkit.methods.qp.direct",
    "toolkit.methods.qp.qpsolvers_backend",
    "toolkit.methods.qp.cvxpy_backend",
    "toolkit.methods.mpc",  # receding-horizon NMPC
    "toolkit.methods.torque.tsid",  # torque level: task-space inverse dynamics
    "toolkit.methods.torque.hqp",
    "toolkit.methods.peers.ddp_mpc",  # peers: Crocoddyl, pin-pink (the extra rcmkit[peers])
    "toolkit.methods.peers.pink_ik",
)
#: The entry-point group plugins declare their methods in.
ENTRY_POINT_GROUP = "rcmkit.methods"

Factory = Callable[..., Method]


@dataclass(frozen=True)
class MethodEntry:
    """One registered method.

    Attributes:
        name: the method name (``--method NAME``).
        factory: ``factory(problem, **options) -> Method``.
        kind: ``builtin``, ``plugin`` or ``runtime``.
        origin: where it comes from, e.g. ``toolkit.methods.neural.vprnn``, ``rcmkit-dls 0.1.0
            (entry point dls = rcmkit_dls:DLS)``, ``registered at run time``.
    """

    name: str
    factory: Factory
    kind: str
    origin: str


@dataclass(frozen=True)
class PluginFailure:
    """A plugin entry point (or one name of it) that could not be registered.

    Attributes:
        names: the method names it would have provided (the entry point's name when its
            object could not be loaded).
        origin: distribution, version and entry point.
        message: what went wrong (one line).
        blocks: whether asking for ``names`` fails (False for a name clash: the earlier
            method of that name stays usable).
    """

    names: tuple[str, ...]
    origin: str
    message: str
    blocks: bool = True

    def line(self) -> str:
        """The one-line report."""
        return f"plugin {self.origin}: {self.message}"


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def _dist_label(ep: md.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    head = f"{dist.name} {dist.version}" if dist is not None else "(unknown distribution)"
    return f"{head} (entry point {ep.name} = {ep.value})"


class MethodRegistry:
    """Name -> :class:`MethodEntry` for every method, with the plugins' failures.

    Loaded lazily on first use (built-ins first, then plugins in distribution-name order);
    :meth:`reload` reads the families and the entry points again (run-time registrations
    are kept).

    Args:
        families: built-in family modules.
        group: the entry-point group of plugins (None: no plugins).
    """

    def __init__(self, families: Iterable[str] = FAMILIES, group: str | None = ENTRY_POINT_GROUP):
        self.families = tuple(families)
        self.group = group
        self._entries: dict[str, MethodEntry] | None = None
        self._runtime: dict[str, MethodEntry] = {}
        self._base: dict[str, MethodEntry] | None = None  # the built-ins alone
        self._failures: list[PluginFailure] = []
        self._missing: dict[str, str] = {}  # family module -> import error (backend missing)
        self._unavailable: dict[str, str] = {}  # method -> install hint (its library is missing)

    # ------------------------------------------------------------------ loading
    def reload(self) -> None:
        """Forget the loaded families and plugins; the next use reads them again."""
        self._entries = None
        self._base = None

    def _load(self) -> dict[str, MethodEntry]:
        """Every method: the built-ins, then the plugins (imported here, isolated)."""
        if self._entries is not None:
            return self._entries
        entries = dict(self._load_base())
        if self.group is not None:
            self._load_plugins(entries)
        entries.update(self._runtime)  # run-time registrations shadow (replace=True)
        self._entries = entries
        return entries

    def _load_base(self) -> dict[str, MethodEntry]:
        """The built-in families and the run-time registrations: no plugin is imported."""
        if self._base is not None:
            return {**self._base, **self._runtime}
        entries: dict[str, MethodEntry] = {}
        self._failures = []
        self._missing = {}
        self._unavailable = {}
        for mod_name in self.families:
            try:
                mod = importlib.import_module(mod_name)
            except ModuleNotFoundError as e:
                if e.name != mod_name:
                    self._missing[mod_name] = str(e)
                continue
            for name, fac in mod.methods().items():
                entries[name] = MethodEntry(name, fac, "builtin", mod_name)
            # a family whose library is missing names its methods and the install hint
            for name, hint in getattr(mod, "unavailable", dict)().items():
                self._unavailable[name] = hint
        self._base = entries
        return {**entries, **self._runtime}

    def _lookup(self, name: str) -> MethodEntry | None:
        """The entry of ``name``, importing the plugins only when no built-in has that name."""
        if self._entries is not None:
            return self._entries.get(name)
        entry = self._load_base().get(name)
        return entry if entry is not None else self._load().get(name)

    def _load_plugins(self, entries: dict[str, MethodEntry]) -> None:
        assert self.group is not None
        eps = sorted(md.entry_points(group=self.group),
                     key=lambda ep: (getattr(getattr(ep, "dist", None), "name", "") or "", ep.name))
        for ep in eps:
            origin = _dist_label(ep)
            try:
                obj = _isolated(ep.load)
            except Exception as e:  # noqa: BLE001 - a broken plugin must not break the others
                self._failures.append(PluginFailure((ep.name,), origin, f"cannot load: {_one_line(e)}"))
                continue
            is_method_class = isinstance(obj, type) and issubclass(obj, Method)
            if isinstance(obj, ModuleType) or (callable(getattr(obj, "methods", None))
                                               and not is_method_class):
                try:
                    found = _isolated(obj.methods)
                    if not isinstance(found, dict):
                        raise TypeError(f"methods() returned {type(found).__name__}, not a dict")
                except Exception as e:  # noqa: BLE001
                    self._failures.append(PluginFailure((ep.name,), origin,
                                                        f"methods() failed: {_one_line(e)}"))
                    continue
            elif callable(obj):
                found = {ep.name: obj}
            else:
                self._failures.append(PluginFailure((ep.name,), origin,
                                                    f"{type(obj).__name__} object is neither a "
                                                    "method factory nor a family with methods()"))
                continue
            for name, fac in found.items():
                if not isinstance(name, str) or not callable(fac):
                    self._failures.append(PluginFailure((str(name),), origin,
                                                        f"method '{name}' has no callable factory"))
                elif name in entries:
                    prev = entries[name]
                    self._failures.append(PluginFailure(
                        (name,), origin, f"method '{name}' clashes with the {prev.kind} method "
                        f"from {prev.origin}; ignored", blocks=False))
                else:
                    entries[name] = MethodEntry(name, fac, "plugin", origin)

    # ------------------------------------------------------------------ queries
    def entries(self) -> dict[str, MethodEntry]:
        """Every usable method, in `rcmkit list` order (a copy)."""
        return dict(self._load())

    def names(self) -> list[str]:
        """Names of the methods that can run here."""
        return list(self._load())

    def failures(self, names: Iterable[str] | None = None) -> list[PluginFailure]:
        """The plugins' failures (only those concerning ``names`` when given).

        For ``names`` that are all built-in (or registered at run time) no plugin is
        imported, and the answer is empty: those methods use no plugin.
        """
        if names is not None:
            wanted = set(names)
            if wanted <= set(self._load_base()):
                return []
        self._load()
        if names is None:
            return list(self._failures)
        return [p for p in self._failures if wanted & set(p.names)]

    def unavailable(self) -> dict[str, str]:
        """Built-in methods whose library is missing here: name -> install hint."""
        self._load_base()
        return dict(self._unavailable)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self._lookup(name) is not None

    # ------------------------------------------------------------------ changes
    def register(self, name: str, factory: Factory, *, replace: bool = False) -> MethodEntry:
        """Register ``factory`` under ``name`` for this process.

        Registering a name again at run time replaces the earlier run-time registration
        (re-running a notebook cell); a built-in or plugin name needs ``replace=True``.

        Raises:
            PluginError: not a name, not callable, or a built-in / plugin name without
                ``replace``.
        """
        if not isinstance(name, str) or not name.strip() or "," in name or name != name.strip():
            raise PluginError(f"a method name must be a non-empty string without commas or "
                              f"surrounding spaces, got {name!r}")
        if not callable(factory):
            raise PluginError(f"the factory of method '{name}' is not callable "
                              f"({type(factory).__name__})")
        current = self._load().get(name)
        if current is not None and current.kind != "runtime" and not replace:
            raise PluginError(f"method '{name}' already exists ({current.kind}, from "
                              f"{current.origin}); pass replace=True to shadow it")
        entry = MethodEntry(name, factory, "runtime", "registered at run time")
        self._runtime[name] = entry
        self._load()[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Drop a run-time registration (a shadowed built-in or plugin comes back).

        Raises:
            PluginError: ``name`` was not registered at run time.
        """
        if name not in self._runtime:
            raise PluginError(f"method '{name}' was not registered at run time")
        del self._runtime[name]
        self.reload()

    # ------------------------------------------------------------------ use
    def make(self, name: str, problem: Problem, **options: Any) -> Method:
        """Instantiate method ``name`` for ``problem``.

        Raises:
            UnknownMethodError: no such method (message lists the available ones).
            SolverNotFound: the method's backend is not installed.
            PluginError: the plugin providing ``name`` is broken, its factory raised
                (not an :class:`~toolkit.core.exceptions.RcmkitError`) or returned no Method.
        """
        entry = self._lookup(name)
        reg = self._entries if self._entries is not None else self._load_base()
        if entry is None and name in self._unavailable:
            raise SolverNotFound(f"method '{name}' needs a library that is not installed here "
                                 f"({self._unavailable[name]})")
        if entry is None:
            blocking = [p for p in self.failures([name]) if p.blocks]
            if blocking:
                raise PluginError(blocking[0].line())
            if difflib.get_close_matches(name, list(reg), n=1, cutoff=0.8):
                raise UnknownMethodError(name, list(reg))
            if name.startswith(("qp-", "cvxpy-")):
                raise SolverNotFound(
                    f"method '{name}' needs a solver that is not installed here "
                    f"(pip install 'qpsolvers[open_source_solvers]' cvxpy); available: {', '.join(reg)}"
                )
            raise UnknownMethodError(name, list(reg))
        if entry.kind == "builtin":
            return entry.factory(problem, **options)
        from toolkit.core.exceptions import RcmkitError

        try:
            method = entry.factory(problem, **options)
        except RcmkitError:
            raise  # the plugin's own one-line error (e.g. OptionError from check_options)
        except Exception as e:  # noqa: BLE001 - a plugin's fault is reported in one line
            raise PluginError(f"method '{name}' from {entry.origin} failed to build: "
                              f"{_one_line(e)}") from e
        if not isinstance(method, Method):
            raise PluginError(f"method '{name}' from {entry.origin} returned "
                              f"{type(method).__name__}, not a toolkit.methods.base.Method")
        if method.name != name:  # tables and run files name a method as it was asked for
            setattr(method, "name", name)  # noqa: B010 - an instance attribute over the ClassVar
        return method


class PluginExit(Exception):  # noqa: N818 - it reports an exit, it is not one
    """A plugin called ``sys.exit`` (or raised another ``BaseException``) while loading."""


def _isolated(load: Callable[[], Any]) -> Any:
    """``load()`` (a plugin's import or ``methods()``) kept from the command's exit and stdout.

    Whatever it prints (through ``sys.stdout`` or file descriptor 1) goes to stderr, so a
    command's stdout (``--json``) stays the command's; a ``sys.exit`` or any other
    ``BaseException`` but ``KeyboardInterrupt`` becomes :class:`PluginExit`, a failure of
    that plugin like an exception.
    """
    import contextlib
    import os
    import sys

    saved = None
    try:
        sys.stdout.flush()
        saved = os.dup(1)
        os.dup2(2, 1)
    except (OSError, ValueError, AttributeError):
        saved = None
    try:
        with contextlib.redirect_stdout(sys.stderr):
            return load()
    except (KeyboardInterrupt, Exception):
        raise
    except BaseException as e:  # SystemExit, GeneratorExit, ...: the plugin's, not ours
        code = getattr(e, "code", None)
        raise PluginExit(f"{type(e).__name__}({code!r}) while loading" if code is not None
                         else f"{type(e).__name__} while loading") from None
    finally:
        if saved is not None:
            with contextlib.suppress(OSError, ValueError):
                sys.stderr.flush()
                os.dup2(saved, 1)
            os.close(saved)


#: The registry of this process (``rcmkit`` and every study use it).
REGISTRY = MethodRegistry()


def registry() -> dict[str, Factory]:
    """Name -> factory for every available method (a copy)."""
    return {name: e.factory for name, e in REGISTRY.entries().items()}


def available_methods(command: CommandKind | str | None = None) -> list[str]:
    """Names of the methods that can run here; only those commanding ``command`` when given.

    A method's command kind is its factory's ``command`` attribute (a Method class used as
    its own factory has it); a factory without one counts as a velocity method.
    """
    if command is None:
        return REGISTRY.names()
    kind = CommandKind(command)
    return [n for n, e in REGISTRY.entries().items()
            if CommandKind(getattr(e.factory, "command", CommandKind.VELOCITY)) is kind]


def make_method(name: str, problem: Problem, **options: Any) -> Method:
    """Instantiate method ``name`` for ``problem`` (see :meth:`MethodRegistry.make`)."""
    return REGISTRY.make(name, problem, **options)


def register_method(name: str, factory: Factory, *, replace: bool = False) -> MethodEntry:
    """Register ``factory(problem, **options) -> Method`` as method ``name`` in this process.

    The method is then known to :func:`make_method`, :func:`toolkit.sim.loop.run`,
    :func:`toolkit.apps.compare.compare` and ``rcmkit list`` in this process. Worker processes
    of a parallel sweep do not see it: for a method the studies run, install a plugin (see
    ``docs/METHODS.md``).

    Raises:
        PluginError: see :meth:`MethodRegistry.register`.
    """
    return REGISTRY.register(name, factory, replace=replace)
