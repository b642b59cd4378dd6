"""The schema of a problem file: one pydantic model per section, strict about every key.

Each ``[section]`` is a model that forbids unknown keys; each value is typed by a
validator of :mod:`toolkit.problem.validators`. :func:`parse_problem_file` validates a
parsed TOML dict against :class:`ProblemFile` and turns the first pydantic error into one
line naming the dotted key: an unknown key gets the nearest valid name, a missing
required key says what it must hold, a wrong type says what it got.

The schema checks structure and types only; what a value means (limits ordered, q0 inside
them, a known robot, ...) is checked by the section builders (:mod:`toolkit.problem.sections`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from toolkit.core.params import Compliance
from toolkit.core.values import describe_value, type_name
from toolkit.model.trajectories import KINDS
from toolkit.problem.dynamics import Disturbances, DynamicsSettings
from toolkit.problem.validators import (
    XYZ,
    Boolean,
    FiniteNumber,
    FiniteNumbers,
    Integer,
    Matrix3x3,
    NumberOrXYZ,
    Seed,
    String,
    did_you_mean,
    problem_error,
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, populate_by_name=False)


class ProblemSection(_Strict):
    """``[problem]``: name, description, duration [s], dt [s]."""

    name: String
    description: String = ""
    duration: FiniteNumber = 20.0
    dt: FiniteNumber = 1.0e-3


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

    name: String | None = None
    urdf: String | None = None
    flange_frame: String | None = None
    tool_length: FiniteNumber = 0.30
    lock: dict[str, FiniteNumber] | None = None
    tool_axis: XYZ = [0.0, 0.0, 1.0]
    tool_offset: XYZ = [0.0, 0.0, 0.0]


class StartSection(_Strict):
    """``[start]``: initial joint angles q0 [rad]."""

    q0: FiniteNumbers


class TrocarSection(_Strict):
    """``[trocar]``: absolute point [m] or distance from the tip along the shaft at q0."""

    point: XYZ | None = None
    distance_from_tip: FiniteNumber | None = None
    offset: XYZ = [0.0, 0.0, 0.0]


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

    kind: String
    center: XYZ | None = None
    offset: XYZ = [0.0, 0.0, 0.0]
    amplitude: NumberOrXYZ | None = None
    period: NumberOrXYZ | None = None
    phase: XYZ | None = None
    radius: FiniteNumber | None = None
    scale: FiniteNumber | None = None
    u: XYZ | None = None
    v: XYZ | None = None
    file: String | None = None
    smoothing: String | None = None
    knots: FiniteNumber | None = None
    rotation: Matrix3x3 | None = None
    placement: String | None = None


class LimitsSection(_Strict):
    """``[limits]``: alpha [1/s], velocity scale, position [rad] and velocity [rad/s] limits."""

    alpha: FiniteNumber = 10.0
    velocity_scale: FiniteNumber = 1.0
    q_min: FiniteNumbers | None = None
    q_max: FiniteNumbers | None = None
    qd_max: FiniteNumbers | None = None


class ParamsBlock(_Strict):
    """Preset name (default: ``vprnn`` for qp, ``rnn`` for rnn) and numeric overrides."""

    preset: String | None = None
    h0: FiniteNumber | None = None
    h1: FiniteNumber | None = None
    h2: FiniteNumber | None = None
    h3: FiniteNumber | None = None
    h4: FiniteNumber | None = None
    k1: FiniteNumber | None = None
    k2: FiniteNumber | None = None
    beta: FiniteNumber | None = None
    # "lambda" is a Python keyword; the TOML key is spelled lambda.
    lambda_: FiniteNumber | None = Field(default=None, alias="lambda")
    t3: Literal["mu", "mu_rcm"] | None = None  # the T3 objective (core.params.T3_OBJECTIVES)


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
    q0_noise: FiniteNumber = 0.0
    trocar_noise: FiniteNumber = 0.0


_DYNAMICS = DynamicsSettings()
_DISTURBANCES = Disturbances()


class DisturbancesSection(_Strict):
    """``[dynamics.disturbances]``: each off by default (see :class:`toolkit.sim.dynamics.Disturbances`).

    ``incision_stiffness`` [N/m] lateral spring at the trocar; ``tip_force`` [N] constant world
    force at the tip; ``sensor_noise`` [rad] std of joint-position noise, ``noise_seed``;
    ``delay_ticks`` control delay; ``mass_scale`` the controller model's masses times this.
    """

    # defaults are those of the plant's own Disturbances (one source)
    incision_stiffness: FiniteNumber = _DISTURBANCES.incision_stiffness
    tip_force: XYZ = list(_DISTURBANCES.tip_force)
    sensor_noise: FiniteNumber = _DISTURBANCES.sensor_noise
    noise_seed: Seed = _DISTURBANCES.noise_seed
    delay_ticks: Integer = _DISTURBANCES.delay_ticks
    mass_scale: FiniteNumber = _DISTURBANCES.mass_scale


class GainsSection(_Strict):
    """``[dynamics.gains]``: Table I's halved compliance gains (defaults), 3 or 7 values each."""

    K_X: XYZ = list(Compliance().K_X)
    D_X: XYZ = list(Compliance().D_X)
    K_N: XYZ = list(Compliance().K_N)
    D_N: XYZ = list(Compliance().D_N)
    K_N2: FiniteNumbers | None = None
    K_D2: FiniteNumbers | None = None


class DynamicsSection(_Strict):
    """``[dynamics]``: the regime and the dynamic regime's set-up (:mod:`toolkit.problem.dynamics`)."""

    # defaults are those of DynamicsSettings (one source); None: the settings' per-joint default
    regime: String = _DYNAMICS.regime
    feedback: String = _DYNAMICS.feedback
    mode: String = _DYNAMICS.mode
    projector: String = _DYNAMICS.projector
    physics_dt: FiniteNumber = _DYNAMICS.physics_dt
    integrator: String = _DYNAMICS.integrator
    gravity: Boolean = _DYNAMICS.gravity
    friction_viscous: FiniteNumbers | None = None
    saturate: Boolean = _DYNAMICS.saturate
    tool_mass: FiniteNumber | None = None
    armature: FiniteNumbers | None = None
    rcm_reference: String = _DYNAMICS.rcm_reference
    feedforward: String = _DYNAMICS.feedforward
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


def format_key(loc: tuple) -> str:
    """A pydantic error location as the dotted key of the file (``limits.q_min[2]``)."""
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


def _unknown_key_message(loc: tuple) -> str:
    """Message for an unknown key, with the nearest valid name suggested."""
    key = str(loc[-1])
    valid = _valid_keys(_model_at(loc[:-1]))
    where = "section" if len(loc) == 1 else "key"
    return f"unknown {where}; {did_you_mean(key, valid)}allowed: {', '.join(valid)}"


def _validation_message(err: dict) -> str:
    loc = tuple(err["loc"])
    kind = err["type"]
    if kind == "extra_forbidden":
        return _unknown_key_message(loc)
    if kind == "missing":
        what = _REQUIRED_HELP.get(format_key(loc))
        return "required key is missing" + (f"; expected {what}" if what else "")
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a table ([{format_key(loc)}] section), got {type_name(err.get('input'))}"
    if kind == "literal_error":
        allowed = err.get("ctx", {}).get("expected", "")
        return f"must be one of {allowed}, got {describe_value(err.get('input'))}"
    msg = str(err["msg"])
    if msg.startswith("Value error, "):
        return msg[len("Value error, "):]
    return msg.replace("Input should be", "must be") + f", got {describe_value(err.get('input'))}"


def parse_problem_file(raw: Any, path: str | None) -> ProblemFile:
    """The structure of a parsed problem file: known sections and keys, required keys, types.

    Raises:
        ProblemError: one line naming the file and the dotted key (an unknown key first: a
            typo in a key's name also makes the real key "missing").
    """
    if not isinstance(raw, dict):
        raise problem_error(f"a problem must be a table of sections, got {type_name(raw)}", path)
    try:
        return ProblemFile.model_validate(raw)
    except ValidationError as e:
        errs = e.errors()
        err = next((x for x in errs if x["type"] == "extra_forbidden"), errs[0])
        raise problem_error(_validation_message(dict(err)), path,
                            format_key(tuple(err["loc"]))) from None
