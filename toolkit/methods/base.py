"""The one interface every online method answers: QP solvers, neural dynamics, null-space.

A method is built for a problem, reset to the start state, then asked once per control
tick for a command::

    method = make_method("vprnn", problem)
    method.reset(problem.q0)
    sol = method.step(k, t, q)      # -> TickSolution; sol.x is q_dot (7,)

**The command contract.** The class attribute :attr:`Method.command` (a
:class:`CommandKind`) says what ``sol.x`` is:

* ``velocity`` (the default, every built-in family): ``x`` is the joint velocity q̇ (n,)
  [rad/s]. The subclass writes ``_step(k, t, q)``; ``step``'s ``qdot`` argument is ignored.
  Valid in both regimes (kinematic: integrated exactly; dynamic: the compliance controller's
  reference).
* ``torque``: ``x`` is the joint torque tau (n,) [N m] sent to the actuators. The subclass
  writes ``_step(k, t, q, qdot)`` and gets the measured joint velocity ``qdot`` (n,) [rad/s]
  beside the measured ``q``. Valid in the dynamic regime only (the kinematic regime has no
  torque input and refuses such a method before the first tick); the plant saturates,
  adds friction and disturbances as it does to the compliance controller's torque.

``step`` is written once, here, and never raises: a subclass implements ``_step``; a fault
inside it is a ``failed`` tick with q_dot = 0 and the error in ``extras``, and a command that
is not a finite (7,) vector becomes a ``nan`` tick with q_dot = 0. A failing tick is a
:class:`TickSolution` with a non-success ``status`` and the evidence in ``extras``; ``x`` is
always finite (zeros unless the method supplies its own fallback), so no NaN enters the
integration. The QP families share one ``_step`` (:class:`toolkit.methods.qp.base.QPMethod`).

The same guard holds for a torque method, with its limit check in torque: a zero torque
stands in for a raise or a non-finite command (the plant then feels gravity and friction
only: no safe stop exists at the torque level without a controller, and saying so is the
status's job), ``step`` without ``qdot`` is a ``failed`` tick, and the joint-limit box of
q̇ does not apply to x. Instead a finite torque beyond the arm's effort limits
(:func:`toolkit.model.rigid_body.effort_limits`, the URDF ``effort``; joints whose limit is
missing, zero or infinite are not checked) by more than :data:`TORQUE_TOL` turns
``optimal``/``ok``/``inaccurate`` into ``outside_limits``, the excess in
``extras["torque_violation"]``. A torque method's statuses certify its own tasks only: the
position and velocity limits of the plant state it produces are checked by the simulator
after the tick (:mod:`toolkit.sim.dynamics.run`).

The KKT residuals of the reduced QP are :mod:`toolkit.tickqp.reduced`'s (``kkt_residuals`` here is
:func:`toolkit.tickqp.reduced.residuals_np`, kept under its old name).
"""

from __future__ import annotations

import math
import traceback
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, ClassVar

import numpy as np

from toolkit.core.exceptions import OptionError
from toolkit.model.metrics import HARD_LIMIT_TOL
from toolkit.problem import Problem
from toolkit.tickqp.reduced import residuals_np as kkt_residuals

__all__ = ["LIMIT_TOL", "TASK_TOL", "TORQUE_TOL", "CommandKind", "Method", "Status", "TickSolution",
           "box_violation", "check_options", "joint_box", "kkt_residuals"]


class CommandKind(str, Enum):
    """What a method's command ``TickSolution.x`` is (the class attribute ``Method.command``)."""

    VELOCITY = "velocity"  # joint velocity q_dot (n,) [rad/s]; _step(k, t, q)
    TORQUE = "torque"  # joint torque tau (n,) [N m]; _step(k, t, q, qdot); dynamic regime only

    def __str__(self) -> str:
        return self.value


class Status(str, Enum):
    """Per-tick outcome of a method: one meaning for every method.

    ================ ======= ===============================================================
    status           success meaning (every method)
    ================ ======= ===============================================================
    ``optimal``      yes     QP families: converged, KKT residuals within the profile's
                             tolerance, command inside the joint-limit box
    ``ok``           yes     methods without an optimality certificate (neural dynamics,
                             null-space): the command meets the method's own tasks and lies
                             inside the joint-limit box
    ``inaccurate``   no      a command was returned but it does not meet the tasks/KKT
                             conditions to tolerance (QP: residuals above tolerance or not
                             certified; null-space: the box scaling or the damping leaves a
                             task residual above :data:`TASK_TOL`); still the command sent
    ``outside_limits`` no    the command leaves the tick's joint-limit box
                             ``max(-qd_max, alpha (q_min - q)) <= q_dot <=
                             min(qd_max, alpha (q_max - q))`` by more than :data:`LIMIT_TOL`
                             (set by :meth:`Method.step` for every method, replacing
                             ``optimal``/``ok``/``inaccurate``); still the command sent.
                             Torque methods: the torque exceeds the effort limits by
                             more than :data:`TORQUE_TOL` (the box does not apply).
                             Dynamic regime: also a tick after which the plant's joint
                             angles or velocity are beyond the limits, whatever the method
                             said among ok/optimal/inaccurate
                             (:mod:`toolkit.sim.dynamics.run`)
    ``infeasible``   no      the tick's constraints cannot all hold (empty box, or no q_dot
                             in the box meets the equality tasks: checked with
                             :mod:`toolkit.tickqp.feasibility` whenever a QP solver fails); the
                             command is the method's fallback
    ``failed``       no      the method raised or returned no point, on a feasible tick
    ``nan``          no      non-finite input or output; the command is q_dot = 0
    ``timeout``      no      exceeded the per-tick time budget (:func:`toolkit.sim.loop.run`)
    ``not_installed`` no     backend missing
    ================ ======= ===============================================================

    A status that already names a failure (``infeasible``, ``failed``, ``nan``, ...) is kept
    even when the command is outside the box: the first reason is the one reported.
    """

    OPTIMAL = "optimal"  # converged, residuals within the requested tolerance
    INACCURATE = "inaccurate"  # returned a point whose residuals exceed the tolerance
    OUTSIDE_LIMITS = "outside_limits"  # the command leaves the joint-limit box
    INFEASIBLE = "infeasible"  # the tick's constraints cannot all hold (box vs equalities)
    FAILED = "failed"  # solver raised or returned no point / garbage
    NAN = "nan"  # non-finite input or output detected
    TIMEOUT = "timeout"  # exceeded the per-tick time budget
    NOT_INSTALLED = "not_installed"  # backend missing
    OK = "ok"  # methods without an optimality certificate (neural dynamics, null-space)

    def __str__(self) -> str:
        return self.value


SUCCESS_STATUSES = frozenset({Status.OPTIMAL, Status.OK})
#: Statuses that :meth:`Method.step` turns into ``outside_limits`` when the command leaves
#: the joint-limit box (the others already say why the tick is not a success).
LIMIT_CHECKED = frozenset({Status.OPTIMAL, Status.OK, Status.INACCURATE})
#: [rad/s] A command may leave the tick's joint-limit box by at most this much and keep its
#: status: the one hard-limit tolerance, :data:`toolkit.model.metrics.HARD_LIMIT_TOL` (solvers
#: stop at a tolerance: high_accuracy QPs stay within 1e-8 of the box).
LIMIT_TOL = HARD_LIMIT_TOL
#: [N m] A torque command may exceed the arm's effort limits by at most this much and keep its
#: status (torque methods; a solver's bound tolerance, far below a motor's resolution).
TORQUE_TOL = 1e-6
#: [m/s] A task residual ``|J x - v|_inf`` above this makes a null-space tick ``inaccurate``
#: (the feasibility tolerance of :mod:`toolkit.tickqp.feasibility`).
TASK_TOL = 1e-7


def joint_box(problem: Problem, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tick's joint-limit box (DESIGN §2.4) at ``q``: ``(lb, ub)`` (7,) [rad/s].

    ``lb = max(-qd_max, alpha (q_min - q))``, ``ub = min(qd_max, alpha (q_max - q))``; empty
    (some lb > ub) when q is already beyond a position limit.
    """
    a = problem.alpha
    lb = np.maximum(-problem.qd_max, a * (problem.q_min - q))
    ub = np.minimum(problem.qd_max, a * (problem.q_max - q))
    return lb, ub


def box_violation(x: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """How far [rad/s] ``x`` lies outside ``[lb, ub]`` (infinity norm; 0 inside)."""
    return float(max(0.0, np.max(x - ub), np.max(lb - x)))


@dataclass
class TickSolution:
    """Result of one tick of any method (shape of qpsolvers' ``Solution``).

    Attributes:
        x: (n,) the command (always finite): the joint velocity q_dot [rad/s] for a
            ``velocity`` method, the joint torque tau [N m] for a ``torque`` method
            (:attr:`Method.command`).
        status: the tick's :class:`Status`.
        y: (m_eq,) equality duals, when the method has them.
        z_box: (7,) box duals (qpsolvers sign convention: > 0 at the upper bound,
            < 0 at the lower bound), when available.
        build_time: [s] spent building the tick's problem data.
        solve_time: [s] spent in the solver proper.
        primal_residual, dual_residual, duality_gap: KKT residuals of the reduced QP as
            qpsolvers/qpbenchmark define them (infinity norms), or None.
        extras: method-specific evidence (iterations, solver messages, delta, ...).
        box_violation: [rad/s] ``box_violation(x, *joint_box(problem, q))`` when the method's
            own compiled tick computed it together with x (same formula, held equal by a
            test), with NaN for a non-finite x; :meth:`Method.step` then uses it instead of
            recomputing. None (the default): :meth:`Method.step` checks x itself. A method
            that changes ``x`` after setting it must reset it to None.
    """

    x: np.ndarray
    status: Status = Status.OK
    y: np.ndarray | None = None
    z_box: np.ndarray | None = None
    build_time: float = 0.0
    solve_time: float = 0.0
    primal_residual: float | None = None
    dual_residual: float | None = None
    duality_gap: float | None = None
    extras: dict[str, Any] = field(default_factory=dict)
    box_violation: float | None = None

    @property
    def found(self) -> bool:
        """Whether the tick succeeded."""
        return self.status in SUCCESS_STATUSES

    @property
    def kkt_residual(self) -> float | None:
        """max(primal, dual, gap) when all three are known, else None."""
        vals = (self.primal_residual, self.dual_residual, self.duality_gap)
        if any(v is None for v in vals):
            return None
        return float(max(abs(v) for v in vals))  # type: ignore[arg-type]

    def is_optimal(self, eps: float) -> bool:
        """Whether all three KKT residuals are at most ``eps``."""
        r = self.kkt_residual
        return r is not None and math.isfinite(r) and r <= eps


def check_options(name: str, options: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """Merge ``options`` into ``defaults``; unknown keys are rejected.

    Raises:
        OptionError: an option name that ``defaults`` does not have.
    """
    bad = sorted(set(options) - set(defaults))
    if bad:
        raise OptionError(
            f"method '{name}' has no option(s) {', '.join(bad)}; "
            f"allowed: {', '.join(sorted(defaults))}"
        )
    out = dict(defaults)
    out.update(options)
    return out


class Method:
    """Base class of every online method.

    Subclasses set ``name`` and implement :meth:`reset` and :meth:`_step`; :meth:`step` is
    final. ``meta()`` says what the method did (parameters, how singular W was handled,
    limits policy, ...), and goes into every run file. ``command`` says what the method
    commands (module docstring): a velocity method implements ``_step(k, t, q)``, a torque
    method ``_step(k, t, q, qdot)``.
    """

    name: ClassVar[str] = "method"
    has_kkt: ClassVar[bool] = False  # whether step() fills the KKT residuals
    #: what ``TickSolution.x`` is: a joint velocity (default) or a joint torque
    command: ClassVar[CommandKind] = CommandKind.VELOCITY

    #: whether ``command`` is ``torque`` (set per class from ``command``)
    _torque: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any):
        super().__init_subclass__(**kwargs)
        cls.command = CommandKind(cls.command)  # a plain "torque" string is accepted too
        cls._torque = cls.command is CommandKind.TORQUE
        if "step" in cls.__dict__:
            # A subclass written against the old interface (overriding ``step``): its
            # ``step`` is its ``_step``, so the one guard of Method.step still applies.
            cls._step = cls.__dict__["step"]  # type: ignore[method-assign]
            cls.step = Method.step  # type: ignore[method-assign]

    def __init__(self, problem: Problem, **options: Any):
        self.problem = problem
        self.options = options
        self.nq = problem.robot.nq  # n joints: the length of q and of q_dot
        # the joint-limit box's constants per joint, for the status check of every tick (step)
        a = float(problem.alpha)
        self._alpha = a
        self._box = list(zip(np.asarray(problem.qd_max, dtype=float).tolist(),
                             (a * np.asarray(problem.q_min, dtype=float)).tolist(),
                             (a * np.asarray(problem.q_max, dtype=float)).tolist()))
        #: (n,) effort limits [N m] a torque command is checked against (inf: not known)
        self.tau_max: np.ndarray | None = _known_effort(problem) if self._torque else None

    def reset(self, q0: np.ndarray) -> None:
        """Start a run at q0 (clears any warm start / network state)."""

    #: whether :meth:`prepare` has run
    prepared: bool = False
    #: whether the default :meth:`_prepare` runs one dry tick (the built-in families, whose
    #: compiled code is built or loaded at their first call, set it; a method with side
    #: effects per tick leaves it False and does its one-off work in ``__init__``/``_prepare``)
    dry_tick: ClassVar[bool] = False

    def prepare(self) -> None:
        """Do every one-off piece of work before t = 0 (the simulator calls it before the loop).

        Compilation, loading of compiled code, solver set-up and first calls belong here, not
        in the first tick; the simulator times this call and reports it as ``setup_s``.
        Idempotent. Subclasses extend :meth:`_prepare`.
        """
        if self.prepared:
            return
        self.prepared = True
        self._prepare()

    def _prepare(self) -> None:
        """Default set-up: with ``dry_tick``, one dry tick at the start state (q0, t0), then a reset.

        Whatever a method builds lazily at its first tick (compiled Functions, buffers) is
        built here; the simulator resets the method again before its first real tick.
        """
        if not self.dry_tick:
            return
        q0 = np.array(self.problem.q0, dtype=float)
        self.reset(q0.copy())
        self.step(0, float(self.problem.times()[0]), q0, np.zeros(self.nq))
        self.reset(q0.copy())

    def step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray | None = None) -> TickSolution:
        """The command for tick ``k`` at time ``t`` [s], configuration ``q`` (n,) [rad].

        ``qdot`` (n,) [rad/s]: the measured joint velocity, passed to a torque method's
        ``_step(k, t, q, qdot)`` (a torque method stepped without it gets a ``failed``
        tick); a velocity method ignores it. ``x`` is the joint velocity of a velocity
        method, the joint torque of a torque method (:attr:`command`).

        Never raises. A fault inside :meth:`_step` is a ``failed`` tick with q_dot = 0, the
        error in ``extras["error"]`` and its traceback in ``extras["traceback"]``; a command
        that is not a finite (7,) vector is a ``nan`` tick with q_dot = 0 (the discarded
        command's duals and residuals are dropped; the command is kept in
        ``extras["discarded_x"]``). A finite command that leaves the tick's joint-limit box
        (:func:`joint_box`) by more than :data:`LIMIT_TOL` turns ``optimal``, ``ok`` and
        ``inaccurate`` into ``outside_limits`` (the violation in ``extras["box_violation"]``,
        the method's own status in ``extras["method_status"]``); the command is unchanged.
        When the method's compiled tick already computed the violation
        (``sol.box_violation``), that figure is used (NaN there is a ``nan`` tick).
        A torque method's x is checked against the effort limits instead (module docstring):
        beyond them by more than :data:`TORQUE_TOL` is ``outside_limits``, the excess [N m]
        in ``extras["torque_violation"]``.
        """
        if self._torque:
            return self._torque_step(k, t, q, qdot)
        try:
            sol = self._step(k, t, q)
        except Exception as e:  # noqa: BLE001 - a tick fault is a status, not a crash
            return _raised(e, self.nq)
        x = sol.x
        v = sol.box_violation  # the method's compiled check of this x, or None
        if v is None:
            # a finite sum means every entry is finite (NaN and inf propagate through a sum)
            if x is None or np.shape(x) != (self.nq,) or not (math.isfinite(x.sum())
                                                              or np.all(np.isfinite(x))):
                return self._discard(sol)
        elif not math.isfinite(v) or np.shape(x) != (self.nq,):
            return self._discard(sol)
        if sol.status in LIMIT_CHECKED:
            if v is None:
                v = self._box_violation(x, q)
            if v > LIMIT_TOL:
                sol.extras["box_violation"] = v
                sol.extras["method_status"] = str(sol.status)
                sol.status = Status.OUTSIDE_LIMITS
        return sol

    def _torque_step(self, k: int, t: float, q: np.ndarray, qdot: np.ndarray | None) -> TickSolution:
        """:meth:`step` for a torque method: the same guard, the effort limits for the box."""
        if qdot is None:
            return TickSolution(x=np.zeros(self.nq), status=Status.FAILED,
                                extras={"error": "a torque method needs the measured joint "
                                                 "velocity: step(k, t, q, qdot)"})
        try:
            sol = self._step(k, t, q, qdot)  # type: ignore[call-arg]
        except Exception as e:  # noqa: BLE001 - a tick fault is a status, not a crash
            return _raised(e, self.nq)
        x = sol.x
        if x is None or np.shape(x) != (self.nq,) or not np.all(np.isfinite(x)):
            return self._discard(sol)
        sol.box_violation = None  # the joint-velocity box does not apply to a torque
        if sol.status in LIMIT_CHECKED:
            v = float(np.max(np.abs(x) - self.tau_max))  # type: ignore[operator]
            if v > TORQUE_TOL:
                sol.extras["torque_violation"] = v
                sol.extras["method_status"] = str(sol.status)
                sol.status = Status.OUTSIDE_LIMITS
        return sol

    def _discard(self, sol: TickSolution) -> TickSolution:
        """A ``nan`` tick: the non-finite or misshapen command replaced by zeros, no residuals."""
        sol.extras["discarded_x"] = sol.x
        sol.x = np.zeros(self.nq)
        sol.status = Status.NAN
        sol.y = sol.z_box = None
        sol.primal_residual = sol.dual_residual = sol.duality_gap = None
        sol.box_violation = None
        return sol

    def _box_violation(self, x: np.ndarray, q: np.ndarray) -> float:
        """``box_violation(x, *joint_box(problem, q))`` with the box's constants precomputed.

        Per joint ``max(|x| - qd_max, x - (alpha q_max - alpha q), (alpha q_min - alpha q) - x)``,
        in plain floats: for a handful of joints faster than the same in numpy (small-array
        call overhead).
        """
        a, v = self._alpha, 0.0
        for xi, qi, (qd, lo, hi) in zip(x.tolist(), np.asarray(q).tolist(), self._box):
            aq = a * qi
            w = max(abs(xi) - qd, xi + aq - hi, lo - aq - xi)
            if w > v:
                v = w
        return v

    def floor_calls(self, q: np.ndarray, t: float) -> dict[str, Any]:
        """Zero-argument calls of the tick's compiled parts at (q, t), for the bench floors.

        ``{}`` (the default): none; ``rcmkit bench`` times each call and reports the tick's
        overhead over their sum.
        """
        return {}

    def _step(self, k: int, t: float, q: np.ndarray) -> TickSolution:  # pragma: no cover
        """The method's tick (may raise; :meth:`step` guards it).

        A torque method implements ``_step(self, k, t, q, qdot)`` instead.
        """
        raise NotImplementedError

    def meta(self) -> dict[str, Any]:
        """JSON-serialisable description of the method and its parameters."""
        return {"method": self.name, "options": {k: _json(v) for k, v in self.options.items()}}


def _raised(e: Exception, n: int) -> TickSolution:
    """The ``failed`` tick of a method that raised: zero command, the error and its traceback."""
    return TickSolution(x=np.zeros(n), status=Status.FAILED,
                        extras={"error": f"{type(e).__name__}: {e}",
                                "traceback": traceback.format_exc(limit=3)})


def _known_effort(problem: Problem) -> np.ndarray:
    """The arm's effort limits (n,) [N m]; inf where the URDF gives none (missing, 0 or inf)."""
    from toolkit.model.rigid_body import effort_limits

    try:
        tau = np.asarray(effort_limits(problem.robot), dtype=float).reshape(-1)
    except Exception:  # noqa: BLE001 - a robot without a Pinocchio model has no known limits
        return np.full(problem.robot.nq, np.inf)
    if tau.shape != (problem.robot.nq,):
        return np.full(problem.robot.nq, np.inf)
    return np.where(np.isfinite(tau) & (tau > 0), tau, np.inf)


def _json(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v
