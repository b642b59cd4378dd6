"""The :class:`Problem`: a validated scenario, ready to run, and its JSON record.

A problem holds the robot with its tool, the start q0, the trocar point r_rcm, the desired
tip path X_d(t), the horizon (duration, dt), the joint limits with the gain alpha of the
position-limit velocity bound ``alpha (q_lim - q)``, the controller parameters (Table I
presets with overrides), the regime and the RCM error form. It is built by
:func:`toolkit.problem.load.problem_from_dict` (or in code) and read by every method;
:meth:`Problem.meta` is the strict-JSON record a run file keeps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from toolkit.core.exceptions import ProblemError
from toolkit.core.params import Compliance, RcmForm, Weights, preset
from toolkit.model.robot import Robot
from toolkit.model.trajectories import Trajectory
from toolkit.problem.dynamics import DynamicsSettings

#: The paper (3-D) RCM form needs n >= 7 joints: its 3 RCM rows and the 3 tracking rows make
#: A q_dot = b square on a 6-joint arm (rank 5 on the shaft, generically 6 off it), so no
#: velocity is left for the manipulability objective. The tangent form (2 rows) needs n >= 6.
PAPER_FORM_MIN_JOINTS = 7


@dataclass
class Problem:
    """A validated scenario, ready to run.

    Attributes:
        name: problem name.
        path: the file it came from (None when built in code).
        robot: the robot with its tool.
        q0: (n,) initial joint angles [rad] (after perturbation), n = ``robot.nq``.
        r_rcm: (3,) trocar point [m] (after perturbation).
        trajectory: desired tip path.
        duration: run length [s]; dt: tick [s].
        alpha: gain [1/s] of the position-limit bound ``alpha (q_lim - q)``.
        q_min, q_max: (n,) position limits [rad] (+-inf: none); qd_max: (n,) velocity limits [rad/s].
        qp_params: QP (22) weights, gains and beta (Table I VPRNN row + overrides).
        rnn_params: RNN of Jin et al. parameters (Table I RNN row + overrides).
        compliance: Table I's torque-level compliance gains (the dynamic regime's controller).
        dynamics: the regime and the dynamic regime's settings (``[dynamics]``).
        rcm_form: the RCM error form (:class:`~toolkit.core.params.RcmForm`), read by every
            method from here.
        seed: perturbation seed.
        description: free text documenting the scenario's choices.
        source: the raw TOML dict (for provenance).
    """

    name: str
    robot: Robot
    q0: np.ndarray
    r_rcm: np.ndarray
    trajectory: Trajectory
    duration: float = 20.0
    dt: float = 1.0e-3
    alpha: float = 10.0
    q_min: np.ndarray = field(default_factory=lambda: np.zeros(0))
    q_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    qd_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    qp_params: Weights = field(default_factory=lambda: preset("vprnn"))
    rnn_params: Weights = field(default_factory=lambda: preset("rnn"))
    compliance: Compliance = field(default_factory=Compliance)
    dynamics: DynamicsSettings = field(default_factory=DynamicsSettings)
    rcm_form: RcmForm = RcmForm.TANGENT
    seed: int = 0
    description: str = ""
    path: str | None = None
    source: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rcm_form = RcmForm.parse(self.rcm_form)
        n = self.robot.nq
        if self.rcm_form is RcmForm.PAPER and n < PAPER_FORM_MIN_JOINTS:
            # 3 tracking + 3 RCM rows: square (rank 5 on the shaft) on 6 joints, no redundancy.
            raise ProblemError(f"'paper' needs at least {PAPER_FORM_MIN_JOINTS} joints (3 tracking "
                               f"+ 3 RCM rows leave no redundancy on the {n}-joint "
                               f"{self.robot.name}); use 'tangent'", path=self.path,
                               field="method.rcm_form")
        if self.q_min.size == 0:
            self.q_min = self.robot.q_min.copy()
        if self.q_max.size == 0:
            self.q_max = self.robot.q_max.copy()
        if self.qd_max.size == 0:
            self.qd_max = self.robot.qd_max.copy()

    @property
    def n_ticks(self) -> int:
        """Number of control ticks ``round(duration / dt)``."""
        return int(round(self.duration / self.dt))

    def times(self) -> np.ndarray:
        """Tick times t_k = k dt, k = 0..n_ticks (n_ticks + 1 values) [s]."""
        return np.arange(self.n_ticks + 1) * self.dt

    def with_(self, **changes: Any) -> Problem:
        """A copy with some attributes replaced (e.g. ``duration=1.0``)."""
        return replace(self, **changes)

    def meta(self) -> dict:
        """Strict-JSON description for run metadata and reports.

        ``robot`` is the robot's full record (:meth:`toolkit.model.robot.Robot.record`: joint names
        = the columns of q, absolute URDF path and SHA-256, lock values, tool frame), from
        which :func:`toolkit.model.robot.robot_from_record` rebuilds it. ``q_min`` / ``q_max``
        hold ``null`` where a joint has no position limit (continuous joints, -inf / +inf),
        flagged by ``q_unbounded`` (n bools); :func:`limits_from_meta` reads them back.
        """
        return {
            "name": self.name,
            "path": self.path,
            "robot": self.robot.record(),
            "urdf": self.robot.urdf_path,
            "flange_frame": self.robot.flange_frame,
            "tool_length": self.robot.tool_length,
            "q0": self.q0.tolist(),
            "r_rcm": self.r_rcm.tolist(),
            "trajectory": {
                "kind": self.trajectory.kind, "center": self.trajectory.center.tolist(),
                **{k: np.asarray(v).tolist() for k, v in self.trajectory.params.items()},
            },
            "duration": self.duration,
            "dt": self.dt,
            "alpha": self.alpha,
            "q_min": _json_limits(self.q_min),
            "q_max": _json_limits(self.q_max),
            "q_unbounded": [not (bool(np.isfinite(a)) and bool(np.isfinite(b)))
                            for a, b in zip(self.q_min, self.q_max)],
            "qd_max": self.qd_max.tolist(),
            "qp_params": self.qp_params.as_dict(),
            "rnn_params": self.rnn_params.as_dict(),
            "compliance": self.compliance.as_dict(),
            "dynamics": self.dynamics.as_dict(),
            "rcm_form": self.rcm_form.value,
            "seed": self.seed,
        }


def _json_limits(v: np.ndarray) -> list[float | None]:
    """Position limits as strict JSON: a number, or ``None`` where the limit is infinite."""
    return [float(x) if np.isfinite(x) else None for x in np.asarray(v, dtype=float)]


def limits_from_meta(meta: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(q_min, q_max)`` of a :meth:`Problem.meta` (``null`` -> -inf / +inf, older files' inf too)."""
    def read(key: str, inf: float) -> np.ndarray:
        return np.array([inf if x is None else float(x) for x in meta[key]], dtype=float)

    return read("q_min", -np.inf), read("q_max", np.inf)
