"""``proxqp-warm``: one persistent ProxSuite dense QP, updated in place and warm-started each tick.

The QP object (n joints, n_eq = 3 + n_rcm, n_in = 0) is created and ``init``-ed at
:meth:`reset` on the QP of the start state (before t = 0; the simulator calls
:meth:`~toolkit.methods.base.Method.prepare` and ``reset`` before its loop), with the
joint-limit box through ProxSuite's dense box API (``box_constraints=True``, ProxSuite
>= 0.6) or, when that is unavailable, as n inequality rows ``lb <= I q_dot <= ub``.
Every later tick calls ``update(H, g, A, b, l_box, u_box)`` on the persistent QP buffers
of :class:`toolkit.tickqp.ReducedQPEvaluator` (one compiled call writes them; no Python-level rebuild;
the preconditioner is kept) and solves with
``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``. Default tolerances: ``eps_abs = 1e-9``,
``eps_rel = 0``, duality gap checked at the same absolute tolerance (qpbenchmark's
high_accuracy settings for proxqp). This module only translates; status, residuals and
fallback are :class:`toolkit.methods.qp.base.QPMethod`'s (a tick without a usable point
drops the persistent QP, so the next tick starts fresh).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method
from toolkit.methods.qp.base import BackendResult, QPMethod, solver_settings
from toolkit.problem import Problem
from toolkit.tickqp import ReducedQP

try:
    import proxsuite
except ImportError:  # pragma: no cover - proxsuite is a core dependency
    proxsuite = None

#: Default outer and inner iteration caps of one solve (see :class:`ProxqpWarm`).
MAX_ITER = 50
MAX_ITER_IN = 50


class ProxqpWarm(QPMethod):
    """Persistent warm-started ProxSuite dense QP (see module docstring).

    Options (beyond :class:`~toolkit.methods.qp.base.QPMethod`):
        eps_abs: absolute tolerance (default: the profile's, 1e-9 at high_accuracy).
        max_iter: outer iteration cap (default :data:`MAX_ITER` = 50).
        max_iter_in: inner iteration cap per outer iteration (default :data:`MAX_ITER_IN` =
            50): a solve makes at most ``max_iter * max_iter_in`` inner iterations (~20 ms
            here; a tick of the shipped problems takes at most 17), and one that stops there
            is a ``timeout`` tick.
        box_api: ``auto`` (default: use the dense box API when present), ``box`` or ``rows``.
        update_preconditioner: recompute the preconditioner at every update (default False).
        warm_start: ``True`` (default) warm start from the previous result, ``False``: cold
            (``NO_INITIAL_GUESS``), for comparison.
    """

    name = "proxqp-warm"
    family = "proxsuite"
    extra_options = ("eps_abs", "max_iter", "max_iter_in", "box_api", "update_preconditioner",
                     "warm_start")

    def __init__(self, problem: Problem, eps_abs: float | None = None,
                 max_iter: int | None = None, max_iter_in: int | None = None,
                 box_api: str = "auto", update_preconditioner: bool = False,
                 warm_start: bool = True, **options: Any):
        if proxsuite is None:  # pragma: no cover
            from toolkit.core.exceptions import SolverNotFound

            raise SolverNotFound("proxqp-warm needs ProxSuite (pip install proxsuite)")
        super().__init__(problem, eps_abs=eps_abs, max_iter=max_iter, max_iter_in=max_iter_in,
                         box_api=box_api,
                         update_preconditioner=update_preconditioner, warm_start=warm_start,
                         **options)
        if box_api not in ("auto", "box", "rows"):
            raise OptionError(f"box_api must be auto, box or rows, got '{box_api}'")
        prof = solver_settings("proxqp", self.tolerance)
        if eps_abs is not None:
            prof.update(eps_abs=float(eps_abs), eps_duality_gap_abs=float(eps_abs))
            self.eps = float(eps_abs)
        self.settings = prof
        self.max_iter = MAX_ITER if max_iter is None else int(max_iter)
        self.max_iter_in = MAX_ITER_IN if max_iter_in is None else int(max_iter_in)
        if self.max_iter < 1 or self.max_iter_in < 1:
            raise OptionError("max_iter and max_iter_in must be at least 1")
        self.box_api = box_api
        self.update_preconditioner = bool(update_preconditioner)
        self.warm_start = bool(warm_start)
        self.use_box = box_api != "rows" and (box_api == "box" or _has_box_api())
        self._qp: Any = None
        self._fresh = False  # the QP was init-ed on the start state and not solved yet

    def reset(self, q0: np.ndarray) -> None:
        """Create and ``init`` a fresh persistent QP on the start state's QP (no warm start).

        The start time is the problem's first tick time; a start state whose QP is unusable
        leaves the QP to be created at the first usable tick.
        """
        super().reset(q0)
        self._qp = None
        t0 = float(self.problem.times()[0])
        data, _, reason = self._build(t0, np.asarray(q0, dtype=float))
        if not reason and data is not None:
            self._qp = self._new_qp(data)
            self._fresh = True

    def _new_qp(self, data: ReducedQP) -> Any:
        # Settings go in before init: setting initial_guess after init and then solving
        # segfaults in ProxSuite 0.8 (seen here).
        n, m = self.n, self.m_eq
        dense = proxsuite.proxqp.dense
        qp = dense.QP(n, m, 0, True) if self.use_box else dense.QP(n, m, n)
        s = qp.settings
        for k, v in self.settings.items():
            setattr(s, k, v)
        s.max_iter = self.max_iter
        s.max_iter_in = self.max_iter_in
        s.verbose = False
        s.initial_guess = (proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                           if self.warm_start else proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS)
        if self.use_box:
            qp.init(data.P, data.c, data.A, data.b, None, None, None, data.lb, data.ub)
        else:
            qp.init(data.P, data.c, data.A, data.b, np.eye(n), data.lb, data.ub)
        self.builds += 1
        return qp

    def _tick_extras(self) -> dict[str, Any]:
        return {"solver": "proxqp", "warm": self._qp is not None and not self._fresh}

    def _forget(self) -> None:
        self._qp = None  # its state may be poisoned: do not warm start from it

    def _solve(self, data: ReducedQP, extras: dict[str, Any]) -> BackendResult:
        """Update the persistent QP to the tick's data (create it at the first tick) and solve."""
        t0 = time.perf_counter()
        if self._qp is None:
            self._qp = self._new_qp(data)
        elif self.use_box:
            self._qp.update(data.P, data.c, data.A, data.b, None, None, None, data.lb,
                            data.ub, update_preconditioner=self.update_preconditioner)
        else:
            self._qp.update(data.P, data.c, data.A, data.b, None, data.lb, data.ub,
                            update_preconditioner=self.update_preconditioner)
        self._qp.solve()
        self._fresh = False
        st = time.perf_counter() - t0
        r = self._qp.results
        info = r.info
        name = info.status.name
        extras.update(solver_status=name, iterations=int(info.iter))
        x = np.array(r.x)
        y = np.array(r.y)
        z = np.array(r.z)
        z_box = z[-self.n:] if z.size >= self.n else None
        return BackendResult(x, y, z_box, certified=name == "PROXQP_SOLVED", message=name,
                             solve_time=st)

    def meta(self) -> dict[str, Any]:
        """Solver, version, settings, box handling, RCM form."""
        m = self._base_meta()
        m.update({"solver": "proxqp (dense, persistent)",
                  "solver_version": getattr(proxsuite, "__version__", None),
                  "settings": dict(self.settings, max_iter=self.max_iter,
                                   max_iter_in=self.max_iter_in),
                  "box_handling": "dense box API" if self.use_box else f"{self.nq} inequality rows",
                  "initial_guess": ("WARM_START_WITH_PREVIOUS_RESULT" if self.warm_start
                                    else "NO_INITIAL_GUESS"),
                  "update_preconditioner": self.update_preconditioner})
        return m


def _has_box_api() -> bool:
    """Whether the installed ProxSuite's dense QP takes ``box_constraints``."""
    try:
        proxsuite.proxqp.dense.QP(1, 0, 0, True)
        return True
    except TypeError:
        return False


def methods() -> dict[str, Callable[..., Method]]:
    """``proxqp-warm`` when ProxSuite is installed."""
    if proxsuite is None:  # pragma: no cover
        return {}
    return {"proxqp-warm": lambda problem, **o: ProxqpWarm(problem, **o)}
