r"""The dense QP of the torque-level methods: persistent buffers, ProxSuite or DAQP, KKT residuals.

One QP in the joint acceleration ``x = q̈`` (n,)::

    min  1/2 x^T H x + g^T x
    s.t. A x = b            (n_eq rows)
         l <= C x <= u      (n_in rows)
         lb <= x <= ub      (box)

:class:`DenseQP` owns the buffers (``H``, ``g``, ``A``, ``b``, ``C``, ``l``, ``u``, ``lb``,
``ub``: numpy arrays allocated once, filled in place by the method every tick) and solves
them with

* ``proxqp``: one persistent ``proxsuite.proxqp.dense.QP`` with the dense box API, created at
  the first solve and then ``update``-d in place and warm-started from the previous result
  (``WARM_START_WITH_PREVIOUS_RESULT``), as :mod:`toolkit.methods.qp.proxqp_warm` does for
  the velocity tick QP; absolute tolerance ``eps`` on the primal and dual residuals and the
  duality gap, relative 0;
* ``daqp``: ``daqp.solve`` (a dual active-set method, exact on its active set), box as simple
  bounds, equalities as ``sense = 5`` rows.

:func:`kkt_residuals` recomputes the residuals of the returned point from the buffers
(infinity norms, the duals in qpsolvers' sign convention: the Lagrangian's stationarity
``H x + g + A^T y + C^T z + z_box = 0`` with ``z > 0`` at an upper bound, ``< 0`` at a
lower one), independently of either solver's own report.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from toolkit.core.exceptions import OptionError

SOLVERS = ("proxqp", "daqp")
_BIG = 1e20  # DAQP's and ProxSuite's "no bound"


@dataclass
class QPResult:
    """One solve: point, duals, whether the solver certified it, its message, iterations, time."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    z_box: np.ndarray
    certified: bool
    message: str
    iterations: int
    solve_time: float


def kkt_residuals(H: np.ndarray, g: np.ndarray, A: np.ndarray, b: np.ndarray, C: np.ndarray,
                  l: np.ndarray, u: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                  x: np.ndarray, y: np.ndarray, z: np.ndarray, z_box: np.ndarray
                  ) -> tuple[float, float, float]:
    """Primal residual, dual residual and duality gap of ``(x, y, z, z_box)`` (infinity norms).

    primal: the largest equality, row-bound and box violation; dual:
    ``|H x + g + A^T y + C^T z + z_box|_inf``; gap:
    ``|x^T H x + g^T x + b^T y + sum(u z+ + l z-) + sum(ub zb+ + lb zb-)|`` (qpsolvers'
    definition; a bound at +-inf adds nothing: its dual's size shows in the dual residual).
    """
    prim = max(0.0, float(np.max(x - ub)), float(np.max(lb - x)))
    r = H @ x + g + z_box
    gap = float(x @ H @ x + g @ x) + _bound_gap(ub, lb, z_box)
    if len(b):
        prim = max(prim, float(np.max(np.abs(A @ x - b))))
        r += A.T @ y
        gap += float(b @ y)
    if len(l):
        Cx = C @ x
        prim = max(prim, float(np.max(Cx - u)), float(np.max(l - Cx)))
        r += C.T @ z
        gap += _bound_gap(u, l, z)
    dual = float(np.max(np.abs(r)))
    return prim, dual, abs(gap) if math.isfinite(gap) else math.inf


def _bound_gap(hi: np.ndarray, lo: np.ndarray, d: np.ndarray) -> float:
    """``sum(hi z+ + lo z-)`` over the finite bounds (an infinite bound adds nothing)."""
    return float(np.where(np.isfinite(hi), hi, 0.0) @ np.maximum(d, 0.0)
                 + np.where(np.isfinite(lo), lo, 0.0) @ np.minimum(d, 0.0))


class DenseQP:
    """Persistent buffers and solver of one dense QP (module docstring).

    Args:
        n: number of variables; n_eq: equality rows; n_in: general inequality rows.
        solver: ``proxqp`` or ``daqp``.
        eps: absolute tolerance.
        max_iter: iteration cap (None: the solver's default).

    Raises:
        OptionError: unknown solver.
    """

    def __init__(self, n: int, n_eq: int, n_in: int, solver: str = "proxqp", eps: float = 1e-9,
                 max_iter: int | None = None):
        if solver not in SOLVERS:
            raise OptionError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.n, self.n_eq, self.n_in = n, n_eq, n_in
        self.solver = solver
        self.eps = float(eps)
        self.max_iter = max_iter
        self.H = np.zeros((n, n))
        self.g = np.zeros(n)
        self.A = np.zeros((n_eq, n))
        self.b = np.zeros(n_eq)
        self.C = np.zeros((n_in, n))
        self.l = np.zeros(n_in)
        self.u = np.zeros(n_in)
        self.lb = np.zeros(n)
        self.ub = np.zeros(n)
        self._qp: Any = None
        self.builds = 0
        if solver == "daqp":
            self._rows = np.zeros((n_eq + n_in, n))
            self._bu = np.zeros(n + n_eq + n_in)
            self._bl = np.zeros(n + n_eq + n_in)
            self._sense = np.zeros(n + n_eq + n_in, dtype=np.int32)
            self._sense[n:n + n_eq] = 5

    def forget(self) -> None:
        """Drop the persistent solver state (the next solve starts cold)."""
        self._qp = None

    def residuals(self, r: QPResult) -> tuple[float, float, float]:
        """:func:`kkt_residuals` of ``r`` on the current buffers."""
        return kkt_residuals(self.H, self.g, self.A, self.b, self.C, self.l, self.u, self.lb,
                             self.ub, r.x, r.y, r.z, r.z_box)

    def solve(self) -> QPResult:
        """Solve the QP held in the buffers."""
        return self._proxqp() if self.solver == "proxqp" else self._daqp()

    # ------------------------------------------------------------------ backends
    def _new_proxqp(self) -> Any:
        import proxsuite

        dense = proxsuite.proxqp.dense
        qp = dense.QP(self.n, self.n_eq, self.n_in, True)
        s = qp.settings
        s.eps_abs = self.eps
        s.eps_rel = 0.0
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.eps
        s.eps_duality_gap_rel = 0.0
        s.verbose = False
        if self.max_iter is not None:
            s.max_iter = int(self.max_iter)
        # settings before init: changing initial_guess after init segfaults ProxSuite 0.8
        s.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        A, b = (self.A, self.b) if self.n_eq else (None, None)
        C, l, u = (self.C, self.l, self.u) if self.n_in else (None, None, None)
        qp.init(self.H, self.g, A, b, C, l, u, self.lb, self.ub)
        self.builds += 1
        return qp

    def _proxqp(self) -> QPResult:
        t0 = time.perf_counter()
        if self._qp is None:
            self._qp = self._new_proxqp()
        else:
            A, b = (self.A, self.b) if self.n_eq else (None, None)
            C, l, u = (self.C, self.l, self.u) if self.n_in else (None, None, None)
            self._qp.update(self.H, self.g, A, b, C, l, u, self.lb, self.ub)
        self._qp.solve()
        st = time.perf_counter() - t0
        r = self._qp.results
        name = r.info.status.name
        z = np.array(r.z)
        out = QPResult(np.array(r.x), np.array(r.y), z[:self.n_in].copy(), z[self.n_in:].copy(),
                       name == "PROXQP_SOLVED", name, int(r.info.iter), st)
        if not out.certified:
            self._qp = None  # its state may be poisoned: do not warm start from it
        return out

    def _daqp(self) -> QPResult:
        import daqp

        n, m_eq = self.n, self.n_eq
        self._rows[:m_eq] = self.A
        self._rows[m_eq:] = self.C
        bu, bl = self._bu, self._bl
        bu[:n], bl[:n] = self.ub, self.lb
        bu[n:n + m_eq] = bl[n:n + m_eq] = self.b
        bu[n + m_eq:], bl[n + m_eq:] = self.u, self.l
        np.clip(bu, -_BIG, _BIG, out=bu)
        np.clip(bl, -_BIG, _BIG, out=bl)
        t0 = time.perf_counter()
        kw: dict[str, Any] = {"primal_tol": self.eps, "dual_tol": self.eps}
        if self.max_iter is not None:
            kw["iter_limit"] = int(self.max_iter)
        x, _, flag, info = daqp.solve(self.H, self.g, self._rows, bu, bl, self._sense, **kw)
        st = time.perf_counter() - t0
        lam = np.asarray(info.get("lam", np.zeros(n + m_eq + self.n_in)), dtype=float)
        return QPResult(np.asarray(x, dtype=float), lam[n:n + m_eq].copy(), lam[n + m_eq:].copy(),
                        lam[:n].copy(), int(flag) == 1, f"daqp exitflag {int(flag)}",
                        int(info.get("iterations", 0)), st)
