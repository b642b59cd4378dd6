"""The closed loop's plant interface, the kinematic plant, the hard-limit stop rule, the tick loop.

One loop drives every regime (:func:`drive`, used by :func:`toolkit.sim.loop.run` and
:func:`toolkit.sim.dynamics.loop.run_closed_loop`). Tick k (t_k = k dt):

1. ``q_seen, qdot_seen = plant.sense(k)``: what the method is given (:class:`Plant`);
2. ``x = command(k, t_k, q_seen, qdot_seen)``: the method's tick (a joint velocity or a
   joint torque, :class:`toolkit.methods.base.CommandKind`);
3. ``end = plant.apply(k, x)``: the plant moves over the tick; a reason (a string) when the
   run cannot go on (the tick failed: the run ends before it, N = k);
4. ``stop(plant.q, plant.v)``, if asked (:func:`limit_stop`): a reason when the state the tick
   reached is beyond the hard limits; the run ends after it (N = k + 1).

Plants (:class:`Plant`):

* :class:`KinematicPlant` (``Regime.KINEMATIC``): exact integration of the commanded
  velocity, ``q(k+1) = q(k) + dt q̇(k)``; the method sees ``q(k)``;
* :class:`toolkit.sim.dynamics.loop.RigidBodyPlant` (``Regime.DYNAMIC``): the rigid-body arm
  under the compliance controller (velocity command) or driven by the torque itself.

**One hard-limit rule.** A state beyond a position limit, or a joint velocity beyond its
limit, by more than :data:`toolkit.model.metrics.HARD_LIMIT_TOL` (1e-6 rad, rad/s) has left the
robot's hard limits. The velocity is the one the joints moved with over the tick: the command
itself in the kinematic regime (the plant moves at it exactly), the plant's velocity in the
dynamic one (the command is a reference or a torque there). The same tolerance marks a
dynamic tick ``outside_limits`` (:func:`toolkit.sim.dynamics.run.dynamic_series`) and the
first violation in the summary (:func:`toolkit.model.metrics.first_limit_violation`), and is
the command-box tolerance of :meth:`toolkit.methods.base.Method.step`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Protocol

import numpy as np

from toolkit.model.metrics import HARD_LIMIT_TOL
from toolkit.problem import Problem
from toolkit.problem.dynamics import Regime

#: ``command(k, t, q_seen, qdot_seen) -> x``: the method's tick as the loop calls it.
Command = Callable[[int, float, np.ndarray, "np.ndarray | None"], np.ndarray]
#: ``stop(q, v)`` after a tick, on the plant's new state: a reason to end the run there, or None.
StopRule = Callable[[np.ndarray, np.ndarray], "str | None"]


class Plant(Protocol):
    """What the closed loop drives: a state, what the method is shown, one move per tick.

    Attributes:
        regime: the :class:`Regime` this plant is.
        q, v: (n,) the plant's state after the last tick (joint angles [rad], the joint
            velocity it moved with [rad/s]), read by the stop rule.
    """

    regime: Regime
    q: np.ndarray
    v: np.ndarray

    def reset(self, q0: np.ndarray) -> None:
        """Start at ``q0`` (at rest), clock at 0, records cleared."""

    def sense(self, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        """What the method is given at tick ``k``: ``(q_seen, qdot_seen)`` (``qdot_seen`` None: none)."""

    def apply(self, k: int, x: np.ndarray) -> str | None:
        """Apply tick ``k``'s command ``x``; None, or why the run cannot go on (the tick is void)."""


class KinematicPlant:
    """Exact integration of the commanded joint velocity: ``q(k+1) = q(k) + dt x(k)``.

    The method sees ``q(k)`` (the simulated state, treated as measured) and no velocity; the
    states are stored in :attr:`Q` ((ticks + 1, n), row k = q(k)).
    """

    regime = Regime.KINEMATIC

    def __init__(self, dt: float, nq: int, ticks: int):
        self.dt, self.nq, self.ticks = float(dt), int(nq), int(ticks)
        self.Q = np.empty((self.ticks + 1, self.nq))
        self.q = self.Q[0]
        self.v = np.zeros(self.nq)

    def reset(self, q0: np.ndarray) -> None:
        """Start at ``q0``."""
        self.Q[0] = q0
        self.q = self.Q[0]
        self.v = np.zeros(self.nq)

    def sense(self, k: int) -> tuple[np.ndarray, None]:
        """``(q(k), None)``."""
        return self.Q[k], None

    def apply(self, k: int, x: np.ndarray) -> None:
        """``q(k+1) = q(k) + dt x``; the joints move at ``x`` over the tick."""
        self.Q[k + 1] = self.Q[k] + self.dt * x
        self.q, self.v = self.Q[k + 1], x

    def states(self, n: int) -> np.ndarray:
        """q(0) .. q(n) ((n + 1, nq))."""
        return self.Q[:n + 1]


def limit_stop(problem: Problem, tol: float = HARD_LIMIT_TOL) -> StopRule:
    """The hard-limit stop rule (``--stop-at-limit``; module docstring) on the plant's state.

    ``stop(q, v)``: a reason when some ``q`` is beyond ``q_min``/``q_max`` or some ``|v|``
    beyond ``qd_max`` by more than ``tol``, else None.
    """
    lo, hi, vmax = problem.q_min - tol, problem.q_max + tol, problem.qd_max + tol

    def stop(q: np.ndarray, v: np.ndarray) -> str | None:
        if np.any(q < lo) or np.any(q > hi):
            j = int(np.argmax(np.maximum(lo - q, q - hi)))
            return f"joint {j + 1} position {q[j]:.6g} rad left its limits"
        if np.any(np.abs(v) > vmax):
            j = int(np.argmax(np.abs(v) - vmax))
            return f"joint {j + 1} velocity {v[j]:.6g} rad/s left its limit"
        return None

    return stop


def drive(plant: Plant, command: Command, times: np.ndarray, ticks: Iterable[int],
          stop: StopRule | None = None) -> tuple[int, str | None, str | None]:
    """Run the loop of the module docstring over ``ticks`` (an iterable of 0, 1, ...).

    The plant must be reset. Returns ``(n, end_reason, stop_reason)``: ``n`` the ticks run
    (the states reached are 0 .. n), ``end_reason`` why the run ended early (the failing
    tick k is not counted: n = k), ``stop_reason`` why the stop rule ended it (n = k + 1).
    """
    n = 0
    for k in ticks:
        q_seen, qdot_seen = plant.sense(k)
        x = command(k, float(times[k]), q_seen, qdot_seen)
        end = plant.apply(k, x)
        if end is not None:
            return k, end, None
        n = k + 1
        if stop is not None:
            reason = stop(plant.q, plant.v)
            if reason is not None:
                return n, None, reason
    return n, None, None


def as_command(x: Any) -> np.ndarray:
    """The command array of a method's answer (a ``TickSolution``-like object or an array)."""
    return np.asarray(getattr(x, "x", x), dtype=float)
