"""Baseline neural dynamics on the paper form W z = l: ZNN (constant gain) and GNN.

* ``znn`` (:class:`ZNN`): the zeroing neural network ``d delta / dt = -beta phi(delta)``
  with ``delta = W z - l`` and a **constant** gain beta (Table I beta = 1e3 by default), i.e.
  the VPRNN without the exp(t) factor. Integrated by the same exact discrete scheme as
  ``vprnn`` (closed form of the saturated error ODE with integrated gain ``G = beta dt``
  per tick, then ``W_k z_k = l_k + delta_k``), so it is exact at the tick instants.
* ``gnn`` (:class:`GNN`): the gradient neural network ``dz/dt = -gamma W^T (W z - l)``
  (gradient flow of 1/2 |W z - l|^2). It has no feed-forward of W_dot, l_dot, so it lags a
  moving solution; that lag is what the "finite-time convergence" comparison shows. Over a
  tick W and l are held at their values at the tick's end instant t_k (the freshest data)
  and the linear ODE is solved **exactly** through the eigen-decomposition of
  ``W^T W = V diag(s) V^T``: ``z(h) = z0 - V diag((1 - exp(-gamma s_i h)) / s_i) V^T W^T
  (W z0 - l)`` (with the limit gamma h for s_i = 0), so no step-size restriction applies.
  gamma defaults to Table I's beta (1e3).

Both return q_dot = z[:7], status ``ok`` (``nan`` when the state stops being finite) and
fill the reduced QP's KKT residuals with y = -[lambda1; lambda2] and the implied box duals.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg as sla

from toolkit.core.exceptions import OptionError
from toolkit.methods.base import Method, TickSolution
from toolkit.methods.neural.vprnn import VPRNN, _PaperNetwork
from toolkit.tickqp import NQ


class ZNN(VPRNN):
    """Zeroing neural network with constant gain; the exact scheme of :class:`VPRNN`.

    Options as :class:`VPRNN` (the clock options have no effect: the gain is constant).
    """

    name = "znn"

    def _gain(self, t1: float, t2: float) -> float:
        return self.beta * (t2 - t1)

    def meta(self) -> dict[str, Any]:
        """As VPRNN, with the constant-gain law."""
        m = super().meta()
        m["clock_policy"] = {"clock": "none (constant gain beta)", "gain_max": self.beta,
                             "gain_max_per_tick": self.beta * self.dt}
        m["law"] = "d delta/dt = -beta phi(delta), exact closed form per tick"
        return m


class GNN(_PaperNetwork):
    """Gradient neural network ``dz/dt = -gamma W^T (W z - l)``, exact per tick (W, l frozen).

    Options as :class:`VPRNN` (clock and saturation options unused) plus ``gamma``
    (``"auto"``, the default: ``gnn_rate / (sigma_min(W)^2 dt)`` from the first tick; or a
    positive number) and ``gnn_rate`` (e-folds of the slowest mode per tick, default 5).
    Extras: ``delta`` (W z - l at the tick), ``delta_norm``, ``V``.
    """

    name = "gnn"
    extra_defaults = {"gamma": "auto", "gnn_rate": 5.0}

    def __init__(self, problem: Any, **options: Any):
        super().__init__(problem, **options)
        g = self.opts["gamma"]
        rate = self.opts["gnn_rate"]
        if not isinstance(rate, (int, float)) or not rate > 0:
            raise OptionError(f"gnn_rate must be a positive number, got {rate!r}")
        self.gnn_rate = float(rate)
        if g == "auto":
            self.gamma: float | None = None  # set from W at the first tick
        elif isinstance(g, (int, float)) and not isinstance(g, bool) and g > 0:
            self.gamma = float(g)
        else:
            raise OptionError(f"gamma must be 'auto' or a positive number, got {g!r}")
        self.sigma_min_W: float | None = None

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:
        d, W, l, rho2, t_build = self._paper_data(q, t)  # noqa: E741 - the paper's l
        t1 = time.perf_counter()
        z = self.z
        if self.t_prev is not None and t > self.t_prev:
            h = t - self.t_prev
            M = W.T @ W
            s, V = sla.eigh(M, check_finite=False)
            s = np.maximum(s, 0.0)
            if self.gamma is None:
                pos = s[s > 1e-14 * max(float(s.max()), 1e-300)]
                s_min = float(pos.min()) if pos.size else 1.0
                self.sigma_min_W = math.sqrt(s_min)
                self.gamma = self.gnn_rate / (s_min * h)
            g0 = W.T @ (W @ z - l)
            gh = self.gamma * h
            with np.errstate(divide="ignore", invalid="ignore"):
                f = np.where(s * gh > 1e-12, -np.expm1(-s * gh) / np.where(s > 0, s, 1.0), gh)
            z = z - V @ (f * (V.T @ g0))
        self.z, self.t_prev = z, t
        delta = W @ z - l
        t2 = time.perf_counter()
        V2 = 0.5 * float(delta @ delta)
        extras = {"delta": delta, "delta_norm": math.sqrt(2.0 * V2), "V": V2, "rho2": rho2}
        return self._finish(d, z, extras, t_build, t2 - t1)

    def meta(self) -> dict[str, Any]:
        """Gain and integration of the GNN."""
        m = super().meta()
        for key in ("clock_policy", "delta_lo", "delta_hi"):
            m.pop(key, None)
        m["gamma"] = self.gamma
        m["gamma_option"] = self.opts["gamma"]
        m["sigma_min_W_first_tick"] = self.sigma_min_W
        m["gnn_rate"] = self.gnn_rate
        m["law"] = ("dz/dt = -gamma W^T (W z - l); exact solution per tick with W, l held at the "
                    "tick's values (eigen-decomposition of W^T W)")
        return m


def methods() -> dict[str, Callable[..., Method]]:
    """The baseline neural dynamics."""
    return {"znn": ZNN, "gnn": GNN}


__all__ = ["GNN", "ZNN", "methods", "NQ"]
