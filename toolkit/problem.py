"""Problems (scenarios): TOML files validated on load into a :class:`Problem`.

A problem gives the robot (and tool length), the initial configuration q0, the trocar
point (absolute, or on the shaft at a distance from the tip at q0), the desired tip
trajectory, duration and time step, joint limits and the gain alpha of the position-limit
velocity bound, the controller parameters (Table I presets by name, with overrides),
the RCM error form, and an optional seeded random perturbation of the start.

Every validation failure raises :class:`toolkit.exceptions.ProblemError` with one line
naming the file, the field and what is allowed.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from toolkit.exceptions import ProblemError, RobotError
from toolkit.presets import NUMERIC_KEYS, PRESETS, preset
from toolkit.robot import Robot, load_robot, robot_by_name
from toolkit.trajectories import KINDS, Trajectory

PROBLEMS_DIR = Path(__file__).resolve().parent.parent / "problems"


# ---------------------------------------------------------------------------- schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False, allow_inf_nan=False)


def _finite(v: Any) -> Any:
    arr = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError("must be finite (no NaN or inf)")
    return v


class ProblemSection(_Strict):
    name: str
    description: str = ""
    duration: float = 20.0
    dt: float = 1.0e-3

    @field_validator("duration", "dt")
    @classmethod
    def _positive(cls, v: float) -> float:
        if not (math.isfinite(v) and v > 0):
            raise ValueError("must be a positive finite number of seconds")
        return v


class RobotSection(_Strict):
    name: str | None = "lwr4p"
    urdf: str | None = None
    flange_frame: str | None = None
    tool_length: float = 0.30

    @field_validator("tool_length")
    @classmethod
    def _len(cls, v: float) -> float:
        if not (math.isfinite(v) and v > 0):
            raise ValueError("must be a positive length in metres")
        return v


class StartSection(_Strict):
    q0: list[float]
    _fin = field_validator("q0")(classmethod(lambda cls, v: _finite(v)))


class TrocarSection(_Strict):
    point: list[float] | None = None
    distance_from_tip: float | None = None
    offset: list[float] = [0.0, 0.0, 0.0]


class TrajectorySection(_Strict):
    kind: str
    center: list[float] | None = None
    offset: list[float] = [0.0, 0.0, 0.0]
    amplitude: float | list[float] | None = None
    period: float | list[float] | None = None
    phase: list[float] | None = None
    radius: float | None = None
    scale: float | None = None
    u: list[float] | None = None
    v: list[float] | None = None


class LimitsSection(_Strict):
    alpha: float = 10.0
    velocity_scale: float = 1.0
    q_min: list[float] | None = None
    q_max: list[float] | None = None
    qd_max: list[float] | None = None


class ParamsBlock(_Strict):
    preset: str
    h0: float | None = None
    h1: float | None = None
    h2: float | None = None
    h3: float | None = None
    h4: float | None = None
    k1: float | None = None
    k2: float | None = None
    beta: float | None = None
    # "lambda" is a Python keyword; the TOML key is spelled lambda.
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)


class ParamsSection(_Strict):
    qp: ParamsBlock = ParamsBlock(preset="vprnn")
    rnn: ParamsBlock = ParamsBlock(preset="rnn")


class MethodSection(_Strict):
    rcm_form: Literal["tangent", "paper"] = "tangent"


class PerturbationSection(_Strict):
    seed: int = 0
    q0_noise: float = 0.0
    trocar_noise: float = 0.0


class ProblemFile(_Strict):
    problem: ProblemSection
    robot: RobotSection = RobotSection()
    start: StartSection
    trocar: TrocarSection
    trajectory: TrajectorySection
    limits: LimitsSection = LimitsSection()
    params: ParamsSection = ParamsSection()
    method: MethodSection = MethodSection()
    perturbation: PerturbationSection = PerturbationSection()


# ---------------------------------------------------------------------------- problem
@dataclass
class Problem:
    """A validated scenario, ready to run.

    Attributes:
        name: problem name.
        path: the file it came from (None when built in code).
        robot: the robot with its tool.
        q0: (7,) initial joint angles [rad] (after perturbation).
        r_rcm: (3,) trocar point [m] (after perturbation).
        trajectory: desired tip path.
        duration: run length [s]; dt: tick [s].
        alpha: gain [1/s] of the position-limit bound ``alpha (q_lim - q)``.
        q_min, q_max: (7,) position limits [rad]; qd_max: (7,) velocity limits [rad/s].
        qp_params: QP (22) weights, gains and beta (Table I VPRNN row + overrides).
        rnn_params: RNN of Jin et al. parameters (Table I RNN row + overrides).
        rcm_form: ``tangent`` (default) or ``paper``.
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
    qp_params: dict = field(default_factory=lambda: preset("vprnn"))
    rnn_params: dict = field(default_factory=lambda: preset("rnn"))
    rcm_form: str = "tangent"
    seed: int = 0
    description: str = ""
    path: str | None = None
    source: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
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
        """JSON-serialisable description for run metadata and reports."""
        return {
            "name": self.name,
            "path": self.path,
            "robot": self.robot.name,
            "urdf": self.robot.urdf_path,
            "tool_length": self.robot.tool_length,
            "q0": self.q0.tolist(),
            "r_rcm": self.r_rcm.tolist(),
            "trajectory": {"kind": self.trajectory.kind, "center": self.trajectory.center.tolist(),
                           **{k: (np.asarray(v).tolist()) for k, v in self.trajectory.params.items()}},
            "duration": self.duration,
            "dt": self.dt,
            "alpha": self.alpha,
            "q_min": self.q_min.tolist(),
            "q_max": self.q_max.tolist(),
            "qd_max": self.qd_max.tolist(),
            "qp_params": _jsonable(self.qp_params),
            "rnn_params": _jsonable(self.rnn_params),
            "rcm_form": self.rcm_form,
            "seed": self.seed,
        }


def _jsonable(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, (list, tuple, np.ndarray)) else v) for k, v in d.items()}


# ---------------------------------------------------------------------------- loading
def _fmt_loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc)


def _unknown_key_message(raw: dict, loc: tuple) -> str:
    """Message for an unknown key, with the nearest valid name suggested."""
    key = str(loc[-1])
    model: Any = ProblemFile
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fld = model.model_fields.get(part)
        if fld is None:
            break
        model = fld.annotation
    valid = list(getattr(model, "model_fields", {}))
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f"did you mean '{close[0]}'? " if close else ""
    return f"unknown key; {hint}allowed: {', '.join(valid)}"


def _vec(v: Any, n: int, path: str, fld: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise ProblemError(f"must be a list of {n} numbers, got {len(a.ravel())}", path=path, field=fld)
    if not np.all(np.isfinite(a)):
        raise ProblemError("must be finite (no NaN or inf)", path=path, field=fld)
    return a


def problem_path(name_or_path: str | Path) -> Path:
    """Resolve a problem argument: a file path, or a name in ``problems/``."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    cand = PROBLEMS_DIR / f"{name_or_path}.toml"
    if cand.is_file():
        return cand
    return p


def load_problem(name_or_path: str | Path) -> Problem:
    """Load and validate a problem TOML file (or a name from ``problems/``).

    Raises:
        ProblemError: one line naming the file, the field and what is allowed.
    """
    path = problem_path(name_or_path)
    spath = str(path)
    if not path.is_file():
        avail = ", ".join(sorted(p.stem for p in PROBLEMS_DIR.glob("*.toml")))
        raise ProblemError(f"no such problem file or name; problems: {avail}", path=spath)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ProblemError(f"not valid TOML ({e})", path=spath) from e
    if not raw:
        raise ProblemError("file is empty; a problem needs [problem], [start], [trocar], [trajectory]", path=spath)
    return problem_from_dict(raw, path=spath)


def problem_from_dict(raw: dict, path: str | None = None) -> Problem:
    """Validate a problem given as a dict (the parsed TOML).

    Raises:
        ProblemError: one line naming the file, the field and what is allowed.
    """
    try:
        pf = ProblemFile.model_validate(raw)
    except ValidationError as e:
        err = e.errors()[0]
        loc = tuple(err["loc"])
        if err["type"] == "extra_forbidden":
            msg = _unknown_key_message(raw, loc)
        elif err["type"] == "missing":
            msg = "required field is missing"
        else:
            msg = err["msg"].replace("Input should be", "must be").replace("Value error, ", "")
        raise ProblemError(msg, path=path, field=_fmt_loc(loc)) from None

    # robot
    try:
        if pf.robot.urdf is not None:
            if pf.robot.flange_frame is None:
                raise ProblemError("a URDF robot needs flange_frame", path=path, field="robot.flange_frame")
            urdf = Path(pf.robot.urdf)
            if not urdf.is_absolute() and path is not None:
                urdf = Path(path).parent / urdf
            robot = load_robot(urdf, pf.robot.flange_frame, pf.robot.tool_length)
        else:
            robot = robot_by_name(pf.robot.name or "lwr4p", pf.robot.tool_length)
    except RobotError as e:
        raise ProblemError(str(e), path=path, field="robot") from None

    nq = robot.nq
    q_min = _vec(pf.limits.q_min, nq, path, "limits.q_min") if pf.limits.q_min else robot.q_min.copy()
    q_max = _vec(pf.limits.q_max, nq, path, "limits.q_max") if pf.limits.q_max else robot.q_max.copy()
    if np.any(q_max <= q_min):
        raise ProblemError("q_max must exceed q_min on every joint", path=path, field="limits")
    qd_max = _vec(pf.limits.qd_max, nq, path, "limits.qd_max") if pf.limits.qd_max else robot.qd_max.copy()
    if not (pf.limits.velocity_scale > 0):
        raise ProblemError("must be positive", path=path, field="limits.velocity_scale")
    qd_max = qd_max * pf.limits.velocity_scale
    if np.any(qd_max <= 0):
        raise ProblemError("velocity limits must be positive", path=path, field="limits.qd_max")
    if not (pf.limits.alpha > 0):
        raise ProblemError("must be a positive gain in 1/s", path=path, field="limits.alpha")

    q0 = _vec(pf.start.q0, nq, path, "start.q0")
    rng = np.random.default_rng(pf.perturbation.seed)
    if pf.perturbation.q0_noise < 0 or pf.perturbation.trocar_noise < 0:
        raise ProblemError("noise levels must be >= 0", path=path, field="perturbation")
    # The trocar and the path are placed from the unperturbed q0: the perturbation moves the
    # start off its targets (tip and trocar), which is what random-start scenarios study.
    if np.any(q0 < q_min) or np.any(q0 > q_max):
        bad = int(np.argmax((q0 < q_min) | (q0 > q_max)))
        raise ProblemError(
            f"joint {bad + 1} = {q0[bad]:.4f} rad is outside its limits "
            f"[{q_min[bad]:.4f}, {q_max[bad]:.4f}]",
            path=path, field="start.q0",
        )
    from toolkit.kinematics import Kinematics

    kin = Kinematics(robot)
    k0 = kin.evaluate(q0)
    tip0 = k0["tip"]
    flange0 = k0["p_flange"]

    tr = pf.trocar
    if (tr.point is None) == (tr.distance_from_tip is None):
        raise ProblemError("give exactly one of point or distance_from_tip", path=path, field="trocar")
    if tr.point is not None:
        r_rcm = _vec(tr.point, 3, path, "trocar.point")
    else:
        s = float(tr.distance_from_tip)  # type: ignore[arg-type]
        if not (0 < s < robot.tool_length):
            raise ProblemError(
                f"must lie on the tool, strictly between 0 and tool_length = {robot.tool_length} m",
                path=path, field="trocar.distance_from_tip",
            )
        axis = (tip0 - flange0) / np.linalg.norm(tip0 - flange0)
        r_rcm = tip0 - s * axis
    r_rcm = r_rcm + _vec(tr.offset, 3, path, "trocar.offset")

    tj = pf.trajectory
    if tj.kind not in KINDS:
        close = difflib.get_close_matches(tj.kind, KINDS, n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ProblemError(f"unknown kind '{tj.kind}'; {hint}allowed: {', '.join(KINDS)}",
                           path=path, field="trajectory.kind")
    center = _vec(tj.center, 3, path, "trajectory.center") if tj.center is not None else tip0.copy()
    center = center + _vec(tj.offset, 3, path, "trajectory.offset")
    tparams: dict[str, Any] = {}
    for key in ("amplitude", "period", "phase", "radius", "scale", "u", "v"):
        val = getattr(tj, key)
        if val is None:
            continue
        arr = np.asarray(val, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise ProblemError("must be finite", path=path, field=f"trajectory.{key}")
        if key in ("phase", "u", "v") or (key == "amplitude" and arr.ndim == 1) or (key == "period" and arr.ndim == 1):
            if arr.shape != (3,):
                raise ProblemError("must be a number or a list of 3 numbers", path=path, field=f"trajectory.{key}")
        if key == "period" and np.any(arr <= 0):
            raise ProblemError("must be positive seconds", path=path, field="trajectory.period")
        tparams[key] = arr.tolist() if arr.ndim else float(arr)
    trajectory = Trajectory(tj.kind, center, tparams)

    def _params(block: ParamsBlock, fld: str) -> dict:
        if block.preset not in PRESETS:
            close = difflib.get_close_matches(block.preset, list(PRESETS), n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise ProblemError(f"unknown preset '{block.preset}'; {hint}allowed: {', '.join(PRESETS)}",
                               path=path, field=f"{fld}.preset")
        over = {k: v for k, v in block.model_dump(exclude={"preset"}).items() if v is not None}
        extra = block.model_extra or {}
        for k, v in extra.items():
            if k not in NUMERIC_KEYS:
                close = difflib.get_close_matches(k, list(NUMERIC_KEYS), n=1)
                hint = f"did you mean '{close[0]}'? " if close else ""
                raise ProblemError(f"unknown key; {hint}allowed: preset, {', '.join(NUMERIC_KEYS)}",
                                   path=path, field=f"{fld}.{k}")
            over[k] = v
        for k, v in over.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ProblemError("must be a finite non-negative number", path=path, field=f"{fld}.{k}")
        return preset(block.preset, **over)

    qp_params = _params(pf.params.qp, "params.qp")
    rnn_params = _params(pf.params.rnn, "params.rnn")

    pert = pf.perturbation
    if pert.q0_noise > 0:
        q0 = np.clip(q0 + rng.normal(0.0, pert.q0_noise, nq), q_min, q_max)
    if pert.trocar_noise > 0:
        r_rcm = r_rcm + rng.normal(0.0, pert.trocar_noise, 3)

    return Problem(
        name=pf.problem.name,
        robot=robot,
        q0=q0,
        r_rcm=r_rcm,
        trajectory=trajectory,
        duration=pf.problem.duration,
        dt=pf.problem.dt,
        alpha=pf.limits.alpha,
        q_min=q_min,
        q_max=q_max,
        qd_max=qd_max,
        qp_params=qp_params,
        rnn_params=rnn_params,
        rcm_form=pf.method.rcm_form,
        seed=pert.seed,
        description=pf.problem.description,
        path=path,
        source=raw,
    )


def list_problems() -> list[str]:
    """Names of the problems shipped in ``problems/``."""
    return sorted(p.stem for p in PROBLEMS_DIR.glob("*.toml"))
