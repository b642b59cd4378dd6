"""Problems (scenarios): TOML files validated on load into a :class:`Problem`.

A problem gives the robot (and tool length), the initial configuration q0, the trocar
point (absolute, or on the shaft at a distance from the tip at q0), the desired tip
trajectory, duration and time step, joint limits and the gain alpha of the position-limit
velocity bound, the controller parameters (Table I presets by name, with overrides),
the RCM error form, and an optional seeded random perturbation of the start.

Every validation failure raises :class:`toolkit.core.exceptions.ProblemError` with one line
naming the file, the field and what is allowed. Checked, in order:

1. the file: exists, is UTF-8 TOML, is not empty;
2. the structure: every section and key known (a typo gets the nearest valid name), every
   required key present, every value of the right type (numbers are TOML ints or floats,
   never booleans or strings; NaN and inf are rejected), every array of the right length;
3. the values: positive dt <= duration, positive tool length, limits ordered, q0 inside the
   limits, known robot, trajectory kind and preset, the kind's own parameters only;
4. the geometry: the desired tip path stays inside the arm's reach sphere (centre: the
   first point fixed in the world, e.g. the LWR shoulder; radius: the remaining link
   lengths plus the tool), the trocar too, and the tip stays between 1 mm and the tool
   length from the trocar over the whole horizon (the tool must pass through the trocar).
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from toolkit.core.exceptions import ProblemError, RobotError
from toolkit.core.params import PARAM_KEYS, PRESETS, Compliance, RcmForm, Weights, preset
from toolkit.core.resources import problems_dir
from toolkit.model.robot import ROBOTS, Robot, load_robot, robot_by_name
from toolkit.model.trajectories import KINDS, SMOOTHINGS, Trajectory, file_sha256, read_samples
from toolkit.problem.dynamics import Disturbances, DynamicsSettings

#: The shipped problem files ``<name>.toml`` (inside the installed package).
PROBLEMS_DIR = problems_dir()

#: Parameters each trajectory kind accepts (besides ``kind``, ``center``, ``offset``).
KIND_PARAMS: dict[str, tuple[str, ...]] = {
    "hold": (),
    "sinusoid": ("amplitude", "period", "phase"),
    "circle": ("radius", "period", "u", "v"),
    "figure_eight": ("amplitude", "period", "u", "v"),
    "butterfly": ("scale", "period", "u", "v"),
    "recorded": ("file", "smoothing", "knots", "scale", "rotation", "placement"),
}

#: Where a recorded path is placed: ``start`` (its first sample at the centre, like every
#: other kind) or ``absolute`` (the transformed samples as they are, plus ``offset``).
PLACEMENTS = ("start", "absolute")

#: Tolerance of the orthonormality and determinant checks of ``trajectory.rotation``.
ROTATION_TOL = 1.0e-6

#: Largest number of ticks ``duration / dt`` of a problem (memory: every state is kept).
MAX_TICKS = 10_000_000

#: Smallest allowed tip-to-trocar distance along the path [m].
MIN_TROCAR_TIP_DISTANCE = 1.0e-3

#: Physical bounds a problem must respect (documented in the README's problem section):
#: a surgical instrument is at most 1 m long; the control period lies between 10 us and
#: 0.1 s; a path period spans at least 10 control ticks (fewer cannot be tracked by the
#: feedback (20)); a joint is commanded at most 50 rad/s (far above any arm's limit, so a
#: typo such as 1e6 is refused); the joint-velocity weight h1 is positive, so the reduced
#: QP's Hessian P = h1 I + ... is positive definite.
MAX_TOOL_LENGTH = 1.0
MIN_DT, MAX_DT = 1.0e-5, 0.1
MIN_TICKS_PER_PERIOD = 10
MAX_JOINT_SPEED = 50.0

#: Peak memory of a closed-loop run per control tick [bytes] (every state, command, metric
#: and tick record is kept; measured with tracemalloc on a vprnn run: about 2.1 kB).
RUN_BYTES_PER_TICK = 2500


# ---------------------------------------------------------------------------- value checks
def _show(v: Any) -> str:
    """A short one-line rendering of an offending value."""
    if isinstance(v, dict):
        return "a table"
    s = repr(v)
    s = s.replace("\n", " ")
    return s if len(s) <= 40 else s[:37] + "..."


def _type_name(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return "an array"
    return type(v).__name__


def _number(v: Any, what: str = "a number") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"must be {what}, got {_type_name(v)} {_show(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise ValueError(f"must be finite, got an integer too large for a float ({_show(v)})") from None
    if not math.isfinite(x):
        raise ValueError(f"must be finite (no nan or inf), got {_show(v)}")
    return x


def _num(v: Any) -> float:
    return _number(v)


def _numbers(v: Any) -> list[float]:
    if not isinstance(v, list):
        raise ValueError(f"must be an array of numbers, got {_type_name(v)} {_show(v)}")
    out = []
    for i, x in enumerate(v):
        try:
            out.append(_number(x))
        except ValueError as e:
            raise ValueError(f"element {i} {e}") from None
    return out


def _vec3(v: Any) -> list[float]:
    out = _numbers(v)
    if len(out) != 3:
        raise ValueError(f"must be an array of 3 numbers [x, y, z], got {len(out)}")
    return out


def _num_or_vec3(v: Any) -> float | list[float]:
    if isinstance(v, list):
        return _vec3(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(
            f"must be a number or an array of 3 numbers, got {_type_name(v)} {_show(v)}")
    return _number(v)


def _mat3(v: Any) -> list[list[float]]:
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(r, list) for r in v):
        raise ValueError("must be a 3x3 matrix given as 3 rows [[r11, r12, r13], [...], [...]], "
                         f"got {_type_name(v)} {_show(v)}")
    rows = []
    for i, r in enumerate(v):
        try:
            rows.append(_vec3(r))
        except ValueError as e:
            raise ValueError(f"row {i} {e}") from None
    return rows


def _string(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"must be a string, got {_type_name(v)} {_show(v)}")
    return v


def _integer(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"must be an integer, got {_type_name(v)} {_show(v)}")
    return v


def _boolean(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"must be true or false, got {_type_name(v)} {_show(v)}")
    return v


def _seed(v: Any) -> int:
    n = _integer(v)
    if not 0 <= n < 2**63:
        raise ValueError(f"must be an integer in [0, 2^63), got {_show(v)}")
    return n


Num = Annotated[float, BeforeValidator(_num)]
Vec = Annotated[list[float], BeforeValidator(_numbers)]
Vec3 = Annotated[list[float], BeforeValidator(_vec3)]
NumOrVec3 = Annotated[Any, BeforeValidator(_num_or_vec3)]
Str = Annotated[str, BeforeValidator(_string)]
Int = Annotated[int, BeforeValidator(_integer)]
Seed = Annotated[int, BeforeValidator(_seed)]
Mat3 = Annotated[list[list[float]], BeforeValidator(_mat3)]
Bool = Annotated[bool, BeforeValidator(_boolean)]


# ---------------------------------------------------------------------------- schema
class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=False)


class ProblemSection(_Strict):
    """``[problem]``: name, description, duration [s], dt [s]."""

    name: Str
    description: Str = ""
    duration: Num = 20.0
    dt: Num = 1.0e-3


class RobotSection(_Strict):
    """``[robot]``: a named robot, or a URDF with its flange frame; locks; the tool frame.

    Keys: ``name``; ``urdf`` (relative to the problem file) and ``flange_frame``;
    ``tool_length`` [m]; ``lock``, a table of joint name -> fixed value [rad, or m for a
    prismatic joint], on or off the chain (``lock = { torso_lift_joint = 0.15 }``);
    ``tool_axis``, the unit tool axis in the flange frame (default [0, 0, 1]);
    ``tool_offset``, flange origin -> shaft start in the flange frame [m] (default 0).
    Continuous joints get no position box from the robot (-inf, +inf); ``[limits]`` q_min
    and q_max may give finite ones.
    """

    name: Str | None = None
    urdf: Str | None = None
    flange_frame: Str | None = None
    tool_length: Num = 0.30
    lock: dict[str, Num] | None = None
    tool_axis: Vec3 = [0.0, 0.0, 1.0]
    tool_offset: Vec3 = [0.0, 0.0, 0.0]


class StartSection(_Strict):
    """``[start]``: initial joint angles q0 [rad]."""

    q0: Vec


class TrocarSection(_Strict):
    """``[trocar]``: absolute point [m] or distance from the tip along the shaft at q0."""

    point: Vec3 | None = None
    distance_from_tip: Num | None = None
    offset: Vec3 = [0.0, 0.0, 0.0]


class TrajectorySection(_Strict):
    """``[trajectory]``: kind, centre (default: tip at q0), offset and the kind's parameters.

    ``kind = "recorded"`` reads ``file`` (CSV with header t,x,y,z or NPZ with t and xyz;
    relative to the problem file), maps each sample into the robot frame as
    ``scale * rotation @ x`` (``rotation``: 3 rows, orthonormal, det +1; default identity;
    ``scale`` default 1, e.g. 0.001 for millimetres), and places it by ``placement``:
    ``start`` (default) shifts it to start at ``center`` (default: tip at q0) + ``offset``;
    ``absolute`` keeps the transformed samples and adds ``offset`` (no ``center``).
    ``smoothing``: ``interpolate`` (default; the cubic through every sample) or
    ``least_squares`` with ``knots`` = knot spacing [s]. The recording must cover the
    problem's duration.
    """

    kind: Str
    center: Vec3 | None = None
    offset: Vec3 = [0.0, 0.0, 0.0]
    amplitude: NumOrVec3 | None = None
    period: NumOrVec3 | None = None
    phase: Vec3 | None = None
    radius: Num | None = None
    scale: Num | None = None
    u: Vec3 | None = None
    v: Vec3 | None = None
    file: Str | None = None
    smoothing: Str | None = None
    knots: Num | None = None
    rotation: Mat3 | None = None
    placement: Str | None = None


class LimitsSection(_Strict):
    """``[limits]``: alpha [1/s], velocity scale, position [rad] and velocity [rad/s] limits."""

    alpha: Num = 10.0
    velocity_scale: Num = 1.0
    q_min: Vec | None = None
    q_max: Vec | None = None
    qd_max: Vec | None = None


class ParamsBlock(_Strict):
    """Preset name (default: ``vprnn`` for qp, ``rnn`` for rnn) and numeric overrides."""

    preset: Str | None = None
    h0: Num | None = None
    h1: Num | None = None
    h2: Num | None = None
    h3: Num | None = None
    h4: Num | None = None
    k1: Num | None = None
    k2: Num | None = None
    beta: Num | None = None
    # "lambda" is a Python keyword; the TOML key is spelled lambda.
    lambda_: Num | None = Field(default=None, alias="lambda")


class ParamsSection(_Strict):
    """``[params.qp]`` and ``[params.rnn]`` blocks."""

    qp: ParamsBlock = ParamsBlock()
    rnn: ParamsBlock = ParamsBlock()


class MethodSection(_Strict):
    """``[method]``: the RCM error form."""

    rcm_form: Literal["tangent", "paper"] = "tangent"


class PerturbationSection(_Strict):
    """``[perturbation]``: seed and standard deviations of the start noise (rad, m)."""

    seed: Seed = 0
    q0_noise: Num = 0.0
    trocar_noise: Num = 0.0


_DYNAMICS = DynamicsSettings()
_DISTURBANCES = Disturbances()


class DisturbancesSection(_Strict):
    """``[dynamics.disturbances]``: each off by default (see :class:`toolkit.sim.dynamics.Disturbances`).

    ``incision_stiffness`` [N/m] lateral spring at the trocar; ``tip_force`` [N] constant world
    force at the tip; ``sensor_noise`` [rad] std of joint-position noise, ``noise_seed``;
    ``delay_ticks`` control delay; ``mass_scale`` the controller model's masses times this.
    """

    # defaults are those of the plant's own Disturbances (one source)
    incision_stiffness: Num = _DISTURBANCES.incision_stiffness
    tip_force: Vec3 = list(_DISTURBANCES.tip_force)
    sensor_noise: Num = _DISTURBANCES.sensor_noise
    noise_seed: Seed = _DISTURBANCES.noise_seed
    delay_ticks: Int = _DISTURBANCES.delay_ticks
    mass_scale: Num = _DISTURBANCES.mass_scale


class GainsSection(_Strict):
    """``[dynamics.gains]``: Table I's halved compliance gains (defaults), 3 or 7 values each."""

    K_X: Vec3 = list(Compliance().K_X)
    D_X: Vec3 = list(Compliance().D_X)
    K_N: Vec3 = list(Compliance().K_N)
    D_N: Vec3 = list(Compliance().D_N)
    K_N2: Vec | None = None
    K_D2: Vec | None = None


class DynamicsSection(_Strict):
    """``[dynamics]``: the regime and the dynamic regime's set-up (:mod:`toolkit.problem.dynamics`)."""

    # defaults are those of DynamicsSettings (one source); None: the settings' per-joint default
    regime: Str = _DYNAMICS.regime
    feedback: Str = _DYNAMICS.feedback
    mode: Str = _DYNAMICS.mode
    projector: Str = _DYNAMICS.projector
    physics_dt: Num = _DYNAMICS.physics_dt
    integrator: Str = _DYNAMICS.integrator
    gravity: Bool = _DYNAMICS.gravity
    friction_viscous: Vec | None = None
    saturate: Bool = _DYNAMICS.saturate
    tool_mass: Num | None = None
    armature: Vec | None = None
    rcm_reference: Str = _DYNAMICS.rcm_reference
    feedforward: Str = _DYNAMICS.feedforward
    gains: GainsSection = GainsSection()
    disturbances: DisturbancesSection = DisturbancesSection()


class ProblemFile(_Strict):
    """A whole problem file."""

    problem: ProblemSection
    robot: RobotSection = RobotSection()
    start: StartSection
    trocar: TrocarSection
    trajectory: TrajectorySection
    limits: LimitsSection = LimitsSection()
    params: ParamsSection = ParamsSection()
    method: MethodSection = MethodSection()
    perturbation: PerturbationSection = PerturbationSection()
    dynamics: DynamicsSection = DynamicsSection()


#: What a required key must hold, for "missing" messages.
_REQUIRED_HELP = {
    "problem": "a [problem] table with at least name",
    "problem.name": "a string",
    "start": "a [start] table with q0",
    "start.q0": "an array of joint angles [rad], one per joint",
    "trocar": "a [trocar] table with point = [x, y, z] or distance_from_tip",
    "trajectory": "a [trajectory] table with at least kind",
    "trajectory.kind": f"one of {', '.join(KINDS)}",
}
#: The paper (3-D) RCM form needs n >= 7 joints: its 3 RCM rows and the 3 tracking rows make
#: A q_dot = b square on a 6-joint arm (rank 5 on the shaft, generically 6 off it), so no
#: velocity is left for the manipulability objective. The tangent form (2 rows) needs n >= 6.
PAPER_FORM_MIN_JOINTS = 7


# ---------------------------------------------------------------------------- problem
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


# ---------------------------------------------------------------------------- loading
def _fail(message: str, path: str | None, fld: str | None = None) -> ProblemError:
    """A one-line :class:`ProblemError` (newlines in the message are flattened)."""
    return ProblemError(" ".join(str(message).split()), path=path, field=fld)


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _model_at(loc: tuple) -> Any:
    """The schema model holding the last key of ``loc`` (None if not a model)."""
    model: Any = ProblemFile
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(model, "model_fields", {})
        fld = fields.get(part)
        if fld is None:
            fld = next((f for f in fields.values() if f.alias == part), None)
        if fld is None:
            return None
        model = fld.annotation
    return model


def _valid_keys(model: Any) -> list[str]:
    return [f.alias or name for name, f in getattr(model, "model_fields", {}).items()]


def _suggest(key: str, valid: list[str] | tuple[str, ...]) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f"did you mean '{close[0]}'? " if close else ""


def _unknown_key_message(loc: tuple) -> str:
    """Message for an unknown key, with the nearest valid name suggested."""
    key = str(loc[-1])
    valid = _valid_keys(_model_at(loc[:-1]))
    where = "section" if len(loc) == 1 else "key"
    return f"unknown {where}; {_suggest(key, valid)}allowed: {', '.join(valid)}"


def _validation_message(err: dict) -> str:
    loc = tuple(err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        return _unknown_key_message(loc)
    if kind == "missing":
        what = _REQUIRED_HELP.get(_fmt_loc(loc))
        return "required key is missing" + (f"; expected {what}" if what else "")
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a table ([{_fmt_loc(loc)}] section), got {_type_name(err.get('input'))}"
    if kind == "literal_error":
        allowed = err.get("ctx", {}).get("expected", "")
        return f"must be one of {allowed}, got {_show(err.get('input'))}"
    msg = str(err["msg"])
    if msg.startswith("Value error, "):
        return msg[len("Value error, "):]
    return msg.replace("Input should be", "must be") + f", got {_show(err.get('input'))}"


def _vec(v: Any, n: int, path: str | None, fld: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise _fail(f"must be an array of {n} numbers (one per joint), got {a.size}", path, fld)
    if not np.all(np.isfinite(a)):
        raise _fail("must be finite (no nan or inf)", path, fld)
    return a


def problem_path(name_or_path: str | Path) -> Path:
    """Resolve a problem argument: a file path, or the name of a shipped problem.

    A path is tried from the working directory first. A shipped problem is found by its
    name (``circle``) or, when no such file exists from the working directory, by the
    path it has in the repository (``problems/circle.toml``), so that command works from
    anywhere, installed or not. An unresolved argument is returned as given.
    """
    p = Path(name_or_path)
    if p.is_file():
        return p
    cands = [PROBLEMS_DIR / f"{name_or_path}.toml"]
    if not p.is_absolute() and len(p.parts) == 2 and p.parts[0] == "problems":
        cands.append(PROBLEMS_DIR / p.name)
    for cand in cands:
        if cand.is_file():
            return cand
    return p


def load_problem(name_or_path: str | Path,
                 overrides: Mapping[str, Any] | Sequence[str] | None = None) -> Problem:
    """Load and validate a problem TOML file (or a name from ``problems/``).

    Args:
        name_or_path: a file path or the name of a shipped problem.
        overrides: dotted TOML keys and values applied to the file before validation,
            as a mapping (``{"problem.duration": 1.0}``) or ``KEY=VALUE`` strings (the
            command line's ``--set``, VALUE in TOML syntax); validated exactly like the file.

    Raises:
        ProblemError: one line naming the file, the field and what is allowed.
    """
    path = problem_path(name_or_path)
    spath = str(path)
    if not path.is_file():
        avail = list_problems()
        hint = _suggest(str(name_or_path), avail)
        raise _fail(f"no such problem file or name; {hint}problems: {', '.join(avail)}", spath)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise _fail(f"not a UTF-8 text file (byte {e.start}); a problem file is TOML",
                    spath) from None
    except OSError as e:
        raise _fail(f"cannot read the file ({e.strerror})", spath) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise _fail(f"not valid TOML ({e})", spath) from None
    except RecursionError:
        raise _fail("not a usable problem file: its tables or arrays are nested too deeply",
                    spath) from None
    if not raw:
        raise _fail("file is empty; a problem needs [problem], [start], [trocar], [trajectory] "
                    "(copy problems/paper_sinusoid.toml)", spath)
    if overrides:
        raw = apply_overrides(raw, overrides, spath)
    return problem_from_dict(raw, path=spath)


def parse_override(item: str, path: str | None = None) -> tuple[str, Any]:
    """``KEY=VALUE`` (``--set``) as (dotted key, value); VALUE is TOML, else a bare string.

    Raises:
        ProblemError: no ``=``, or an empty or malformed key.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key or any(not part.strip() for part in key.split(".")):
        raise _fail(f"--set takes KEY=VALUE with a dotted TOML key (e.g. params.qp.h0=0), "
                    f"got {_show(item)}", path)
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key, value


def apply_overrides(raw: dict, overrides: Mapping[str, Any] | Sequence[str],
                    path: str | None = None) -> dict:
    """A copy of the parsed file ``raw`` with dotted-key overrides applied.

    Tables along the key are created when missing; a key that crosses a value that is not
    a table is refused. Unknown keys are left to the schema, which names them.

    Raises:
        ProblemError: a malformed ``KEY=VALUE`` or a key through a non-table value.
    """
    items = (overrides.items() if isinstance(overrides, Mapping)
             else [parse_override(o, path) for o in overrides])
    out = copy.deepcopy(raw)
    for key, value in items:
        parts = key.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise _fail(f"cannot set {key}: {'.'.join(parts[:i + 1])} is not a table", path,
                            key)
            node = nxt
        node[parts[-1]] = value
    return out


def arm_reach(robot: Robot) -> tuple[np.ndarray, float]:
    """A sphere that contains every reachable tool point: centre (3,) [m] and radius [m].

    The centre is the first point of the chain fixed in the world: the first joint's
    origin, moved to the second joint's origin when that offset lies along the first
    axis (the LWR4+ and Panda shoulders). The radius is the sum of the remaining link
    offsets, the flange offset, the tool offset |tool_offset| (flange -> shaft start) and
    the tool length (an upper bound, exact for a straight arm).
    """
    chain = robot.chain
    T0 = chain[0].placement
    center = T0[:3, 3].copy()
    lengths = [float(np.linalg.norm(c.placement[:3, 3])) for c in chain[1:]]
    t1 = chain[1].placement[:3, 3]
    if np.linalg.norm(np.cross(t1, chain[0].axis)) < 1e-12:
        center = center + T0[:3, :3] @ t1
        lengths = lengths[1:]
    radius = (sum(lengths) + float(np.linalg.norm(robot.flange_placement[:3, 3]))
              + float(np.linalg.norm(robot.tool_offset)) + robot.tool_length)
    return center, float(radius)


def problem_from_dict(raw: dict, path: str | None = None) -> Problem:
    """Validate a problem given as a dict (the parsed TOML).

    The sections are checked in the order of the module docstring, each by its own
    function below; the trocar and the path centre are placed from the unperturbed q0.

    Raises:
        ProblemError: one line naming the file, the field and what is allowed.
    """
    pf = _parse(raw, path)
    _check_time(pf.problem, path)
    robot = _robot(pf.robot, path)
    q_min, q_max, qd_max = _limits(pf.limits, robot, path)
    q0 = _start(pf, q_min, q_max, robot.nq, path)

    from toolkit.model.kinematics import Kinematics

    k0 = Kinematics(robot).evaluate(q0)
    r_rcm = _trocar(pf.trocar, robot, k0["tip"], k0["shaft_start"], path)
    trajectory = _trajectory(pf.trajectory, k0["tip"], path, pf.problem.duration)
    qp_params = _params(pf.params.qp, "vprnn", "params.qp", path)
    rnn_params = _params(pf.params.rnn, "rnn", "params.rnn", path)
    q0, r_rcm = _perturb(pf.perturbation, q0, r_rcm, q_min, q_max)
    _check_periods(trajectory, pf.problem.dt, path)
    dynamics, compliance = _dynamics(pf.dynamics, pf.problem.dt, robot, path)

    problem = Problem(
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
        compliance=compliance,
        dynamics=dynamics,
        rcm_form=RcmForm(pf.method.rcm_form),
        seed=pf.perturbation.seed,
        description=pf.problem.description,
        path=path,
        source=raw,
    )
    check_reachable(problem, path)
    return problem


def _parse(raw: Any, path: str | None) -> ProblemFile:
    """The structure: known sections and keys, required keys, value types."""
    if not isinstance(raw, dict):
        raise _fail(f"a problem must be a table of sections, got {_type_name(raw)}", path)
    try:
        return ProblemFile.model_validate(raw)
    except ValidationError as e:
        errs = e.errors()
        # An unknown key first: a typo in a key name also makes the real key "missing".
        err = next((x for x in errs if x["type"] == "extra_forbidden"), errs[0])
        raise _fail(_validation_message(dict(err)), path, _fmt_loc(tuple(err["loc"]))) from None


def _check_time(pr: ProblemSection, path: str | None) -> None:
    """``[problem]``: a name, 0 < dt <= duration, at most ``MAX_TICKS`` ticks."""
    if not pr.name.strip():
        raise _fail("must be a non-empty string", path, "problem.name")
    if pr.duration <= 0:
        raise _fail(f"must be a positive number of seconds, got {pr.duration}", path,
                    "problem.duration")
    if pr.dt <= 0:
        raise _fail(f"must be a positive number of seconds, got {pr.dt}", path, "problem.dt")
    if pr.dt > pr.duration:
        raise _fail(f"must not exceed duration = {pr.duration} s, got {pr.dt} s", path,
                    "problem.dt")
    if not MIN_DT <= pr.dt <= MAX_DT:
        raise _fail(f"must lie between {MIN_DT:g} and {MAX_DT:g} s, got {pr.dt:g} s", path,
                    "problem.dt")
    if pr.duration / pr.dt > MAX_TICKS:
        raise _fail(f"duration / dt = {pr.duration / pr.dt:.3g} ticks; at most {MAX_TICKS:.0e} "
                    "are allowed (the run keeps every state in memory)", path, "problem.dt")
    need = run_memory_estimate(pr.duration / pr.dt)
    have = available_memory()
    if have is not None and need > have:
        raise _fail(f"a run of duration / dt = {pr.duration / pr.dt:.3g} ticks needs about "
                    f"{need / 2**30:.1f} GiB of memory, more than the {have / 2**30:.1f} GiB "
                    "available here; shorten duration or raise dt", path, "problem.duration")


def _robot(rs: RobotSection, path: str | None) -> Robot:
    """``[robot]``: a URDF with its flange frame, or a built-in robot by name; lock; tool frame."""
    if not 0 < rs.tool_length <= MAX_TOOL_LENGTH:
        raise _fail(f"must be a positive length of at most {MAX_TOOL_LENGTH:g} m, got "
                    f"{rs.tool_length}", path, "robot.tool_length")
    if not np.linalg.norm(rs.tool_axis) > 1e-9:
        raise _fail(f"must be a non-zero direction in the flange frame, got {rs.tool_axis}",
                    path, "robot.tool_axis")
    if not np.linalg.norm(rs.tool_offset) <= MAX_TOOL_LENGTH:
        raise _fail(f"must be at most {MAX_TOOL_LENGTH:g} m from the flange, got "
                    f"{rs.tool_offset}", path, "robot.tool_offset")
    tool: dict[str, Any] = {"lock": dict(rs.lock or {}), "tool_axis": rs.tool_axis,
            "tool_offset": rs.tool_offset}

    def fail(e: RobotError, default: str) -> ProblemError:
        key = getattr(e, "key", None)
        fld = default if key in (None, "urdf", "tool_length") else f"robot.{key}"
        return _fail(str(e), path, fld)

    if rs.urdf is not None:
        if rs.flange_frame is None:
            raise _fail("a URDF robot needs flange_frame (the link the tool is mounted on)", path,
                        "robot.flange_frame")
        urdf = Path(rs.urdf)
        if not urdf.is_absolute() and path is not None:
            urdf = Path(path).parent / urdf
        try:
            return load_robot(urdf, rs.flange_frame, rs.tool_length, name=rs.name, **tool)
        except RobotError as e:
            raise fail(e, "robot.urdf") from None
    if rs.flange_frame is not None:
        raise _fail("only used with urdf; a named robot has its own flange", path,
                    "robot.flange_frame")
    name = rs.name or "lwr4p"
    if name not in ROBOTS:
        raise _fail(f"unknown robot '{name}'; {_suggest(name, list(ROBOTS))}"
                    f"allowed: {', '.join(ROBOTS)} (or give urdf and flange_frame)",
                    path, "robot.name")
    try:
        return robot_by_name(name, rs.tool_length, **tool)
    except RobotError as e:
        raise fail(e, "robot.name") from None


def _limits(lim: LimitsSection, robot: Robot,
            path: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[limits]``: ordered position limits, positive (scaled) velocity limits, alpha > 0."""
    nq = robot.nq
    q_min = robot.q_min.copy() if lim.q_min is None else _vec(lim.q_min, nq, path, "limits.q_min")
    q_max = robot.q_max.copy() if lim.q_max is None else _vec(lim.q_max, nq, path, "limits.q_max")
    if np.any(q_max <= q_min):
        j = int(np.argmax(q_max <= q_min))
        raise _fail(f"q_max must exceed q_min on every joint; joint {j + 1}: "
                    f"q_min = {q_min[j]:.4f}, q_max = {q_max[j]:.4f} rad", path,
                    "limits.q_max" if lim.q_max is not None else "limits.q_min")
    qd_max = (robot.qd_max.copy() if lim.qd_max is None
              else _vec(lim.qd_max, nq, path, "limits.qd_max"))
    if np.any(qd_max <= 0):
        raise _fail("velocity limits must be positive rad/s", path, "limits.qd_max")
    if not lim.velocity_scale > 0:
        raise _fail(f"must be a positive factor, got {lim.velocity_scale}", path,
                    "limits.velocity_scale")
    if not lim.alpha > 0:
        raise _fail(f"must be a positive gain in 1/s, got {lim.alpha}", path, "limits.alpha")
    qd_max = qd_max * lim.velocity_scale
    if not np.all(qd_max <= MAX_JOINT_SPEED):
        j = int(np.argmax(~(qd_max <= MAX_JOINT_SPEED)))
        fld = "limits.velocity_scale" if lim.qd_max is None else "limits.qd_max"
        raise _fail(f"joint {j + 1} velocity limit {qd_max[j]:.4g} rad/s exceeds "
                    f"{MAX_JOINT_SPEED:g} rad/s", path, fld)
    return q_min, q_max, qd_max


def _start(pf: ProblemFile, q_min: np.ndarray, q_max: np.ndarray, nq: int,
           path: str | None) -> np.ndarray:
    """``[start]`` q0 inside the limits; ``[perturbation]`` standard deviations >= 0."""
    q0 = _vec(pf.start.q0, nq, path, "start.q0")
    if np.any(q0 < q_min) or np.any(q0 > q_max):
        bad = int(np.argmax((q0 < q_min) | (q0 > q_max)))
        raise _fail(f"joint {bad + 1} = {q0[bad]:.4f} rad is outside its limits "
                    f"[{q_min[bad]:.4f}, {q_max[bad]:.4f}]", path, "start.q0")
    for key in ("q0_noise", "trocar_noise"):
        if getattr(pf.perturbation, key) < 0:
            raise _fail(f"must be >= 0 (a standard deviation), got {getattr(pf.perturbation, key)}",
                        path, f"perturbation.{key}")
    return q0


def _trocar(tr: TrocarSection, robot: Robot, tip0: np.ndarray, shaft0: np.ndarray,
            path: str | None) -> np.ndarray:
    """``[trocar]``: a point, or a distance from the tip along the shaft at q0 (+ offset).

    ``shaft0`` is the shaft start ``r_{m-1}`` at q0; the shaft runs from it to the tip along
    the tool axis (``tip = r_{m-1} + L a``), so ``(tip - r_{m-1}) / L`` is the world tool axis.
    """
    if (tr.point is None) == (tr.distance_from_tip is None):
        raise _fail("give exactly one of point = [x, y, z] or distance_from_tip", path, "trocar")
    if tr.point is not None:
        r_rcm = np.asarray(tr.point, dtype=float)
    else:
        s = float(tr.distance_from_tip)  # type: ignore[arg-type]
        if not (0 < s < robot.tool_length):
            raise _fail(f"must lie on the tool, strictly between 0 and tool_length = "
                        f"{robot.tool_length} m, got {s}", path, "trocar.distance_from_tip")
        axis = (tip0 - shaft0) / np.linalg.norm(tip0 - shaft0)
        r_rcm = tip0 - s * axis
    return r_rcm + np.asarray(tr.offset, dtype=float)


def run_memory_estimate(n_ticks: float) -> float:
    """Estimated peak memory [bytes] of a closed-loop run of ``n_ticks`` control ticks."""
    return float(n_ticks) * RUN_BYTES_PER_TICK


def available_memory() -> int | None:
    """Memory available to a new run [bytes] (``MemAvailable`` of /proc/meminfo), or None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _check_periods(trajectory: Trajectory, dt: float, path: str | None) -> None:
    """A path period spans at least ``MIN_TICKS_PER_PERIOD`` control ticks."""
    period = trajectory.params.get("period")
    if period is None:
        return
    shortest = float(np.min(np.asarray(period, dtype=float)))
    if shortest < MIN_TICKS_PER_PERIOD * dt:
        raise _fail(f"must span at least {MIN_TICKS_PER_PERIOD} control ticks "
                    f"({MIN_TICKS_PER_PERIOD * dt:g} s at dt = {dt:g} s), got {shortest:g} s",
                    path, "trajectory.period")


def _perturb(pert: PerturbationSection, q0: np.ndarray, r_rcm: np.ndarray, q_min: np.ndarray,
             q_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[perturbation]``: move the start off its targets (tip and trocar), seeded."""
    rng = np.random.default_rng(pert.seed)
    if pert.q0_noise > 0:
        q0 = np.clip(q0 + rng.normal(0.0, pert.q0_noise, q0.size), q_min, q_max)
    if pert.trocar_noise > 0:
        r_rcm = r_rcm + rng.normal(0.0, pert.trocar_noise, 3)
    return q0, r_rcm


def _trajectory(tj: TrajectorySection, tip0: np.ndarray, path: str | None,
                duration: float | None = None) -> Trajectory:
    """``[trajectory]``: a known kind, only its own parameters, each valid; the centre.

    ``duration`` [s] is the problem's, which a recorded path must cover.
    """
    if tj.kind not in KINDS:
        raise _fail(f"unknown kind '{tj.kind}'; {_suggest(tj.kind, KINDS)}"
                    f"allowed: {', '.join(KINDS)}", path, "trajectory.kind")
    allowed = KIND_PARAMS[tj.kind]
    for key in sorted({k for ks in KIND_PARAMS.values() for k in ks}):
        if getattr(tj, key) is not None and key not in allowed:
            ok = ", ".join(allowed) if allowed else "none"
            raise _fail(f"not a parameter of kind '{tj.kind}'; its parameters: {ok}", path,
                        f"trajectory.{key}")
    center = np.asarray(tj.center, dtype=float) if tj.center is not None else tip0.copy()
    center = center + np.asarray(tj.offset, dtype=float)
    if tj.kind == "recorded":
        return _recorded(tj, center, path, duration)
    params: dict[str, Any] = {}
    for key in ("amplitude", "period", "phase", "radius", "scale", "u", "v"):
        val = getattr(tj, key)
        if val is None:
            continue
        fld = f"trajectory.{key}"
        arr = np.asarray(val, dtype=float)
        if key == "amplitude" and tj.kind == "sinusoid" and arr.shape != (3,):
            raise _fail("must be an array of 3 amplitudes [m] (x, y, z)", path, fld)
        if key == "amplitude" and tj.kind == "figure_eight" and arr.ndim != 0:
            raise _fail("must be one number [m] (the half-width of the figure eight)", path, fld)
        if key == "period":
            if tj.kind != "sinusoid" and arr.ndim != 0:
                raise _fail(f"must be one number of seconds for kind '{tj.kind}'", path, fld)
            if np.any(arr <= 0):
                raise _fail(f"must be positive seconds, got {_show(val)}", path, fld)
        if key in ("radius", "scale") and not arr > 0:
            raise _fail(f"must be a positive length in metres, got {val}", path, fld)
        params[key] = arr.tolist() if arr.ndim else float(arr)
    if "u" in params or "v" in params:
        u = np.asarray(params.get("u", [1.0, 0.0, 0.0]))
        v = np.asarray(params.get("v", [0.0, 1.0, 0.0]))
        unit = abs(np.linalg.norm(u) - 1) <= 1e-3 and abs(np.linalg.norm(v) - 1) <= 1e-3
        if not unit or abs(u @ v) > 1e-3:
            raise _fail("u and v must be orthonormal (unit length, u . v = 0) to within 1e-3",
                        path, "trajectory.u" if "u" in params else "trajectory.v")
    return Trajectory(tj.kind, center, params)


def _recorded(tj: TrajectorySection, center: np.ndarray, path: str | None,
              duration: float | None) -> Trajectory:
    """``kind = "recorded"``: the file, its transform into the robot frame, the smoothing.

    The params keep the absolute file path and its SHA-256 (so a run's metadata names
    exactly the data it followed), the smoothing, knots, scale and rotation.
    """
    if tj.file is None:
        raise _fail("required for kind 'recorded': the samples file (CSV with header t,x,y,z "
                    "or NPZ with t and xyz), relative to the problem file", path, "trajectory.file")
    file = Path(tj.file).expanduser()
    if not file.is_absolute():
        file = (Path(path).parent if path is not None else Path.cwd()) / file
    file = file.resolve()
    smoothing = tj.smoothing if tj.smoothing is not None else "interpolate"
    if smoothing not in SMOOTHINGS:
        raise _fail(f"unknown smoothing '{smoothing}'; {_suggest(smoothing, SMOOTHINGS)}"
                    f"allowed: {', '.join(SMOOTHINGS)}", path, "trajectory.smoothing")
    if smoothing == "least_squares" and tj.knots is None:
        raise _fail("least_squares needs knots = the knot spacing in seconds", path,
                    "trajectory.knots")
    if tj.knots is not None:
        if smoothing != "least_squares":
            raise _fail("only used with smoothing = 'least_squares'", path, "trajectory.knots")
        if not tj.knots > 0:
            raise _fail(f"must be a positive knot spacing in seconds, got {tj.knots}", path,
                        "trajectory.knots")
    scale = 1.0 if tj.scale is None else float(tj.scale)
    if not scale > 0:
        raise _fail(f"must be a positive factor (file units to metres), got {tj.scale}", path,
                    "trajectory.scale")
    R = np.eye(3) if tj.rotation is None else np.asarray(tj.rotation, dtype=float)
    if (np.max(np.abs(R @ R.T - np.eye(3))) > ROTATION_TOL
            or abs(np.linalg.det(R) - 1.0) > ROTATION_TOL):
        raise _fail(f"must be a rotation (R R^T = I and det R = +1 to within {ROTATION_TOL:g}); "
                    f"det = {np.linalg.det(R):.6g}", path, "trajectory.rotation")
    placement = tj.placement if tj.placement is not None else "start"
    if placement not in PLACEMENTS:
        raise _fail(f"unknown placement '{placement}'; allowed: {', '.join(PLACEMENTS)}", path,
                    "trajectory.placement")
    if placement == "absolute" and tj.center is not None:
        raise _fail("not used with placement = 'absolute' (the samples place the path; move it "
                    "with offset)", path, "trajectory.center")
    t, _ = read_samples(file, where=path)
    span = float(t[-1] - t[0])
    if duration is not None and duration > span + 1e-9:
        raise _fail(f"{file}: the recording covers {span:.6g} s (t = {t[0]:.6g} .. {t[-1]:.6g}), "
                    f"shorter than problem.duration = {duration:.6g} s", path, "trajectory.file")
    params: dict[str, Any] = {"file": str(file), "sha256": file_sha256(file),
                              "smoothing": smoothing, "scale": scale, "rotation": R.tolist(),
                              "placement": placement}
    if tj.knots is not None:
        params["knots"] = float(tj.knots)
    try:
        tr = Trajectory("recorded", np.zeros(3), params)
    except ProblemError as e:
        raise _fail(str(e).split(": ", 1)[-1], path, e.field) from None
    if placement == "absolute" and tr.recording is not None:
        center = np.asarray(tj.offset, dtype=float) + scale * R @ tr.recording.x0
    return Trajectory("recorded", center, params)


def _params(block: ParamsBlock, default: str, fld: str, path: str | None) -> Weights:
    name = block.preset if block.preset is not None else default
    if name not in PRESETS:
        raise _fail(f"unknown preset '{name}'; {_suggest(name, list(PRESETS))}"
                    f"allowed: {', '.join(PRESETS)}", path, f"{fld}.preset")
    over = {}
    for k in PARAM_KEYS:
        v = getattr(block, "lambda_" if k == "lambda" else k)
        if v is None:
            continue
        if k == "beta" and not v > 0:
            raise _fail(f"must be a positive gain, got {v}", path, f"{fld}.{k}")
        if v < 0:
            raise _fail(f"must be a non-negative number, got {v}", path, f"{fld}.{k}")
        over[k] = v
    w = preset(name, **over)
    if not w.h1 > 0:
        raise _fail(f"must be positive (the joint-velocity weight keeps the QP strictly convex), "
                    f"got {w.h1}", path, f"{fld}.h1")
    return w


def _dynamics(ds: DynamicsSection, dt: float, robot: Robot, path: str | None
              ) -> tuple[DynamicsSettings, Compliance]:
    """``[dynamics]``: known names, a physics step dividing dt, non-negative physics values.

    Per-joint values have the arm's n entries; the friction and armature defaults are the
    arm's (:func:`toolkit.model.rigid_body.default_friction_viscous`,
    :func:`toolkit.model.rigid_body.default_armature`). The dynamic regime needs a URDF with
    inertials and effort limits and, on an arm without 7 joints, its own K_N2 and K_D2.
    """
    from toolkit.core.exceptions import DynamicsError
    from toolkit.model.rigid_body import check_dynamics_ready, default_armature, default_friction_viscous
    from toolkit.problem import dynamics as st

    nq = robot.nq

    for key, allowed in (("regime", st.REGIMES), ("feedback", st.FEEDBACKS), ("mode", st.MODES),
                         ("projector", st.PROJECTORS), ("integrator", st.INTEGRATORS),
                         ("rcm_reference", st.RCM_REFERENCES), ("feedforward", st.FEEDFORWARDS)):
        v = getattr(ds, key)
        if v not in allowed:
            raise _fail(f"unknown value '{v}'; {_suggest(v, list(allowed))}allowed: "
                        f"{', '.join(allowed)}", path, f"dynamics.{key}")
    n = dt / ds.physics_dt if ds.physics_dt > 0 else 0.0
    if not ds.physics_dt > 0 or ds.physics_dt > dt or abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise _fail(f"must be > 0 s and divide the control tick dt = {dt:g} s a whole number of "
                    f"times, got {ds.physics_dt:g}", path, "dynamics.physics_dt")

    def nonneg(v: Any, key: str, n: int | None = None) -> Any:
        if n is not None:
            a = _vec(v, n, path, key)
            if np.any(a < 0):
                raise _fail("must be >= 0", path, key)
            return tuple(float(x) for x in a)
        if not v >= 0:
            raise _fail(f"must be >= 0, got {v:g}", path, key)
        return float(v)

    d = st.DynamicsSettings()
    fv = default_friction_viscous(robot) if ds.friction_viscous is None else nonneg(
        ds.friction_viscous, "dynamics.friction_viscous", nq)
    arm = default_armature(robot) if ds.armature is None else nonneg(ds.armature, "dynamics.armature", nq)
    tool_mass = d.tool_mass if ds.tool_mass is None else nonneg(ds.tool_mass, "dynamics.tool_mass")
    g = ds.gains
    gains = {}
    for key in ("K_X", "D_X", "K_N", "D_N", "K_N2", "K_D2"):
        if getattr(g, key) is not None:
            gains[key] = nonneg(getattr(g, key), f"dynamics.gains.{key}", 3 if len(key) == 3 else nq)
    if ds.regime == "dynamic":
        try:
            check_dynamics_ready(robot)
        except DynamicsError as e:
            raise _fail(str(e), path, "dynamics.regime") from None
        n_table = len(Compliance().K_N2)
        missing = [k for k in ("K_N2", "K_D2") if k not in gains]
        if nq != n_table and missing:
            raise _fail(f"this {nq}-joint arm needs its own per-joint {' and '.join(missing)} "
                        f"({nq} values each; Table I's are for {n_table}-joint arms)", path,
                        f"dynamics.gains.{missing[0]}")
    db = ds.disturbances
    pre = "dynamics.disturbances."
    nonneg(db.incision_stiffness, pre + "incision_stiffness")
    nonneg(db.sensor_noise, pre + "sensor_noise")
    nonneg(db.delay_ticks, pre + "delay_ticks")
    if not db.mass_scale > 0:
        raise _fail(f"must be > 0, got {db.mass_scale:g}", path, pre + "mass_scale")

    dist = Disturbances(float(db.incision_stiffness), (db.tip_force[0], db.tip_force[1], db.tip_force[2]),
                        float(db.sensor_noise), int(db.noise_seed), int(db.delay_ticks),
                        float(db.mass_scale))
    settings = st.DynamicsSettings(ds.regime, ds.feedback, ds.mode, ds.projector,
                                   float(ds.physics_dt), ds.integrator, bool(ds.gravity), fv,
                                   bool(ds.saturate), tool_mass, arm, ds.rcm_reference, dist,
                                   feedforward=ds.feedforward)
    return settings, Compliance(**gains)


def check_reachable(problem: Problem, path: str | None = None, n_samples: int = 2001) -> None:
    """Check that the desired tip path and the trocar are geometrically possible.

    Over a uniform grid of ``n_samples`` times on [0, duration] (plus every tick when
    fewer): the desired tip stays inside the arm's reach sphere (:func:`arm_reach`), the
    trocar is inside it too, and the tip stays between ``MIN_TROCAR_TIP_DISTANCE`` and the
    tool length from the trocar (a straight tool through the trocar reaches no farther).

    Raises:
        ProblemError: naming the violated field, the time and the distances.
    """
    center, radius = arm_reach(problem.robot)
    L = problem.robot.tool_length
    n = min(n_samples, problem.n_ticks + 1)
    times = np.linspace(0.0, problem.duration, max(n, 2))
    X = problem.trajectory.sample(times)  # (n, 3)
    if not np.all(np.isfinite(X)):
        raise _fail("the desired path is not finite", path, "trajectory")
    d_base = np.linalg.norm(X - center, axis=1)
    k = int(np.argmax(d_base))
    if d_base[k] > radius:
        raise _fail(f"desired tip at t = {times[k]:.3f} s is {d_base[k]:.3f} m from the arm's base "
                    f"{np.round(center, 4).tolist()}, beyond its reach of {radius:.3f} m "
                    "(links + tool); move center or shrink the path", path, "trajectory")
    d_rcm_base = float(np.linalg.norm(problem.r_rcm - center))
    if d_rcm_base > radius:
        raise _fail(f"trocar is {d_rcm_base:.3f} m from the arm's base, beyond its reach of "
                    f"{radius:.3f} m", path, "trocar")
    d_tip = np.linalg.norm(X - problem.r_rcm, axis=1)
    k = int(np.argmax(d_tip))
    if d_tip[k] > L:
        raise _fail(f"desired tip at t = {times[k]:.3f} s is {d_tip[k]:.3f} m from the trocar, "
                    f"farther than tool_length = {L} m: a tool through the trocar cannot reach it",
                    path, "trocar")
    k = int(np.argmin(d_tip))
    if d_tip[k] < MIN_TROCAR_TIP_DISTANCE:
        raise _fail(f"desired tip at t = {times[k]:.3f} s is {d_tip[k] * 1e3:.2f} mm from the "
                    f"trocar; it must stay at least {MIN_TROCAR_TIP_DISTANCE * 1e3:.0f} mm inside "
                    "the body", path, "trocar")


def list_problems() -> list[str]:
    """Names of the shipped problems (the ``*.toml`` files of :data:`PROBLEMS_DIR`)."""
    return sorted(p.stem for p in PROBLEMS_DIR.glob("*.toml"))
