"""The section builders: each ``[section]`` of a problem file checked for meaning, built.

Each turns its section into the values a :class:`~toolkit.problem.problem.Problem` holds.

The schema has checked structure and types; here each builder checks what its values mean,
in the order :func:`toolkit.problem.load.problem_from_dict` calls them:

1. ``[problem]``: a name, positive dt <= duration within :mod:`toolkit.problem.bounds`, a
   horizon that fits in memory (:func:`check_time`);
2. ``[robot]``: a known robot, or a URDF with its flange frame; the tool frame (:func:`build_robot`);
3. ``[limits]``: ordered position limits, positive (scaled) velocity limits, alpha > 0;
4. ``[start]``: q0 inside the limits;
5. ``[trocar]``: a point, or a distance from the tip along the shaft at q0;
6. ``[trajectory]``: a known kind with its own parameters only, each valid; a recorded
   path's file, transform and smoothing (:func:`build_trajectory`);
7. ``[params]``: known presets, non-negative overrides, h1 > 0 (so the reduced QP's
   Hessian ``P = h1 I + ...`` is positive definite);
8. ``[perturbation]`` and ``[dynamics]``.

Each raises :class:`~toolkit.core.exceptions.ProblemError` with one line naming the file,
the field and what is allowed.
"""

from __future__ import annotations

import unicodedata
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import DynamicsError, ProblemError, RobotError
from toolkit.core.files import file_sha256
from toolkit.core.params import PARAM_KEYS, PRESETS, Compliance, Weights, preset
from toolkit.core.values import describe_value
from toolkit.model.rigid_body import check_dynamics_ready, default_armature, default_friction_viscous
from toolkit.model.robot import ROBOTS, Robot, load_robot, robot_by_name
from toolkit.model.trajectories import KINDS, SMOOTHINGS, Trajectory, read_samples
from toolkit.problem.bounds import (
    MAX_ALPHA_DT,
    MAX_DT,
    MAX_DYNAMICS_VALUE,
    MAX_FEEDBACK_DT,
    MAX_GAIN,
    MAX_JOINT_ANGLE,
    MAX_JOINT_SPEED,
    MAX_NAME_CHARS,
    MAX_TICKS,
    MAX_TOOL_LENGTH,
    MIN_DT,
    MIN_TICKS_PER_PERIOD,
)
from toolkit.problem.checks import check_run_memory
from toolkit.problem.dynamics import (
    FEEDBACKS,
    FEEDFORWARDS,
    INTEGRATORS,
    MODES,
    PROJECTORS,
    RCM_REFERENCES,
    REGIMES,
    Disturbances,
    DynamicsSettings,
)
from toolkit.problem.schema import (
    DynamicsSection,
    LimitsSection,
    ParamsBlock,
    PerturbationSection,
    ProblemFile,
    ProblemSection,
    RobotSection,
    TrajectorySection,
    TrocarSection,
)
from toolkit.problem.validators import did_you_mean, per_joint_values, problem_error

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


def check_time(pr: ProblemSection, path: str | None) -> None:
    """``[problem]``: a name, 0 < dt <= duration, at most ``MAX_TICKS`` ticks."""
    if not pr.name.strip():
        raise problem_error("must be a non-empty string", path, "problem.name")
    control = next((c for c in pr.name if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")),
                   None)
    if control is not None:
        raise problem_error(f"must be one line of text, without control characters; got "
                            f"{describe_value(pr.name)} (holds {control!r})", path, "problem.name")
    if len(pr.name) > MAX_NAME_CHARS:
        raise problem_error(f"must be at most {MAX_NAME_CHARS} characters, got {len(pr.name)}",
                            path, "problem.name")
    if pr.duration <= 0:
        raise problem_error(f"must be a positive number of seconds, got {pr.duration}", path,
                            "problem.duration")
    if pr.dt <= 0:
        raise problem_error(f"must be a positive number of seconds, got {pr.dt}", path, "problem.dt")
    if pr.dt > pr.duration:
        raise problem_error(f"must not exceed duration = {pr.duration} s, got {pr.dt} s", path,
                            "problem.dt")
    if not MIN_DT <= pr.dt <= MAX_DT:
        raise problem_error(f"must lie between {MIN_DT:g} and {MAX_DT:g} s, got {pr.dt:g} s", path,
                            "problem.dt")
    if pr.duration / pr.dt > MAX_TICKS:
        raise problem_error(f"duration / dt = {pr.duration / pr.dt:.3g} ticks; at most {MAX_TICKS:.0e} "
                            "are allowed (the run keeps every state in memory)", path, "problem.dt")
    check_run_memory(pr.duration / pr.dt, path)


def build_robot(rs: RobotSection, path: str | None) -> Robot:
    """``[robot]``: a URDF with its flange frame, or a built-in robot by name; lock; tool frame."""
    if not 0 < rs.tool_length <= MAX_TOOL_LENGTH:
        raise problem_error(f"must be a positive length of at most {MAX_TOOL_LENGTH:g} m, got "
                            f"{rs.tool_length}", path, "robot.tool_length")
    axis = np.asarray(rs.tool_axis, dtype=float)
    if not np.max(np.abs(axis)) > 0 or not np.linalg.norm(axis / np.max(np.abs(axis))) > 1e-9:
        raise problem_error(f"must be a non-zero direction in the flange frame, got {rs.tool_axis}",
                            path, "robot.tool_axis")
    offset = np.asarray(rs.tool_offset, dtype=float)
    if not (np.max(np.abs(offset)) <= MAX_TOOL_LENGTH and np.linalg.norm(offset) <= MAX_TOOL_LENGTH):
        raise problem_error(f"must be at most {MAX_TOOL_LENGTH:g} m from the flange, got "
                            f"{rs.tool_offset}", path, "robot.tool_offset")
    tool: dict[str, Any] = {"lock": dict(rs.lock or {}), "tool_axis": rs.tool_axis,
            "tool_offset": rs.tool_offset}

    def fail(e: RobotError, default: str) -> ProblemError:
        key = getattr(e, "key", None)
        fld = default if key in (None, "urdf", "tool_length") else f"robot.{key}"
        return problem_error(str(e), path, fld)

    if rs.urdf is not None:
        if rs.flange_frame is None:
            raise problem_error("a URDF robot needs flange_frame (the link the tool is mounted on)", path,
                                "robot.flange_frame")
        urdf = Path(rs.urdf)
        if not urdf.is_absolute() and path is not None:
            urdf = Path(path).parent / urdf
        try:
            return load_robot(urdf, rs.flange_frame, rs.tool_length, name=rs.name, **tool)
        except RobotError as e:
            raise fail(e, "robot.urdf") from None
    if rs.flange_frame is not None:
        raise problem_error("only used with urdf; a named robot has its own flange", path,
                            "robot.flange_frame")
    name = rs.name or "lwr4p"
    if name not in ROBOTS:
        raise problem_error(f"unknown robot '{name}'; {did_you_mean(name, list(ROBOTS))}"
                            f"allowed: {', '.join(ROBOTS)} (or give urdf and flange_frame)",
                            path, "robot.name")
    try:
        return robot_by_name(name, rs.tool_length, **tool)
    except RobotError as e:
        raise fail(e, "robot.name") from None


def build_limits(lim: LimitsSection, robot: Robot, dt: float,
                 path: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[limits]``: ordered position limits, (scaled) velocity limits, alpha.

    The velocity limits times ``velocity_scale`` are positive and at most
    ``MAX_JOINT_SPEED``; the gain satisfies 0 < alpha <= ``MAX_ALPHA_DT / dt``.
    """
    nq = robot.nq
    q_min = robot.q_min.copy() if lim.q_min is None else per_joint_values(lim.q_min, nq, path, "limits.q_min")
    q_max = robot.q_max.copy() if lim.q_max is None else per_joint_values(lim.q_max, nq, path, "limits.q_max")
    for name, q in (("q_min", q_min), ("q_max", q_max)):
        given = getattr(lim, name) is not None
        if given and not np.all(np.abs(q) <= MAX_JOINT_ANGLE):
            j = int(np.argmax(~(np.abs(q) <= MAX_JOINT_ANGLE)))
            raise problem_error(f"joint {j + 1} limit {q[j]:g} rad is beyond +-{MAX_JOINT_ANGLE:g} "
                                "rad (leave the key out to keep the robot's limits)", path,
                                f"limits.{name}")
    if np.any(q_max <= q_min):
        j = int(np.argmax(q_max <= q_min))
        raise problem_error(f"q_max must exceed q_min on every joint; joint {j + 1}: "
                            f"q_min = {q_min[j]:.4f}, q_max = {q_max[j]:.4f} rad", path,
                            "limits.q_max" if lim.q_max is not None else "limits.q_min")
    qd_max = (robot.qd_max.copy() if lim.qd_max is None
              else per_joint_values(lim.qd_max, nq, path, "limits.qd_max"))
    if np.any(qd_max <= 0):
        raise problem_error("velocity limits must be positive rad/s", path, "limits.qd_max")
    if not lim.velocity_scale > 0:
        raise problem_error(f"must be a positive factor, got {lim.velocity_scale}", path,
                            "limits.velocity_scale")
    if not lim.alpha > 0:
        raise problem_error(f"must be a positive gain in 1/s, got {lim.alpha}", path, "limits.alpha")
    if lim.alpha * dt > MAX_ALPHA_DT:
        raise problem_error(f"must satisfy alpha dt <= {MAX_ALPHA_DT:g} (at most "
                            f"{MAX_ALPHA_DT / dt:g} 1/s at dt = {dt:g} s), or the position-limit "
                            f"bound overshoots the limit within one tick; got {lim.alpha:g}",
                            path, "limits.alpha")
    # compared before multiplying: a huge velocity_scale would overflow to inf
    fast = qd_max > MAX_JOINT_SPEED / lim.velocity_scale
    if np.any(fast):
        j = int(np.argmax(fast))
        fld = "limits.velocity_scale" if lim.qd_max is None else "limits.qd_max"
        what = (f"{qd_max[j]:.4g} rad/s x velocity_scale {lim.velocity_scale:g}"
                if lim.velocity_scale != 1.0 else f"{qd_max[j]:.4g} rad/s")
        raise problem_error(f"joint {j + 1} velocity limit {what} exceeds "
                            f"{MAX_JOINT_SPEED:g} rad/s", path, fld)
    qd_max = qd_max * lim.velocity_scale
    if not np.all(qd_max > 0):
        raise problem_error(f"must leave every velocity limit positive, got {lim.velocity_scale:g}",
                            path, "limits.velocity_scale")
    return q_min, q_max, qd_max


def build_start(pf: ProblemFile, q_min: np.ndarray, q_max: np.ndarray, nq: int,
           path: str | None) -> np.ndarray:
    """``[start]`` q0 inside the limits; ``[perturbation]`` standard deviations >= 0."""
    q0 = per_joint_values(pf.start.q0, nq, path, "start.q0")
    if np.any(q0 < q_min) or np.any(q0 > q_max):
        bad = int(np.argmax((q0 < q_min) | (q0 > q_max)))
        raise problem_error(f"joint {bad + 1} = {q0[bad]:.4f} rad is outside its limits "
                            f"[{q_min[bad]:.4f}, {q_max[bad]:.4f}]", path, "start.q0")
    for key in ("q0_noise", "trocar_noise"):
        if getattr(pf.perturbation, key) < 0:
            raise problem_error(f"must be >= 0 (a standard deviation), got {getattr(pf.perturbation, key)}",
                                path, f"perturbation.{key}")
    if pf.perturbation.q0_noise > MAX_JOINT_ANGLE:
        raise problem_error(f"must be at most {MAX_JOINT_ANGLE:g} rad, got "
                            f"{pf.perturbation.q0_noise:g}", path, "perturbation.q0_noise")
    return q0


def build_trocar(tr: TrocarSection, robot: Robot, tip0: np.ndarray, shaft0: np.ndarray,
            path: str | None) -> np.ndarray:
    """``[trocar]``: a point, or a distance from the tip along the shaft at q0 (+ offset).

    ``shaft0`` is the shaft start ``r_{m-1}`` at q0; the shaft runs from it to the tip along
    the tool axis (``tip = r_{m-1} + L a``), so ``(tip - r_{m-1}) / L`` is the world tool axis.
    """
    if (tr.point is None) == (tr.distance_from_tip is None):
        raise problem_error("give exactly one of point = [x, y, z] or distance_from_tip", path, "trocar")
    if tr.point is not None:
        r_rcm = np.asarray(tr.point, dtype=float)
    else:
        s = float(tr.distance_from_tip)  # type: ignore[arg-type]
        if not (0 < s < robot.tool_length):
            raise problem_error(f"must lie on the tool, strictly between 0 and tool_length = "
                                f"{robot.tool_length} m, got {s}", path, "trocar.distance_from_tip")
        axis = (tip0 - shaft0) / np.linalg.norm(tip0 - shaft0)
        r_rcm = tip0 - s * axis
    return r_rcm + np.asarray(tr.offset, dtype=float)



def check_periods(trajectory: Trajectory, dt: float, path: str | None) -> None:
    """A path period spans at least ``MIN_TICKS_PER_PERIOD`` control ticks."""
    period = trajectory.params.get("period")
    if period is None:
        return
    shortest = float(np.min(np.asarray(period, dtype=float)))
    if shortest < MIN_TICKS_PER_PERIOD * dt:
        raise problem_error(f"must span at least {MIN_TICKS_PER_PERIOD} control ticks "
                            f"({MIN_TICKS_PER_PERIOD * dt:g} s at dt = {dt:g} s), got {shortest:g} s",
                            path, "trajectory.period")


def perturb_start(pert: PerturbationSection, q0: np.ndarray, r_rcm: np.ndarray, q_min: np.ndarray,
             q_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[perturbation]``: move the start off its targets (tip and trocar), seeded."""
    rng = np.random.default_rng(pert.seed)
    if pert.q0_noise > 0:
        q0 = np.clip(q0 + rng.normal(0.0, pert.q0_noise, q0.size), q_min, q_max)
    if pert.trocar_noise > 0:
        r_rcm = r_rcm + rng.normal(0.0, pert.trocar_noise, 3)
    return q0, r_rcm


def build_trajectory(tj: TrajectorySection, tip0: np.ndarray, path: str | None,
                duration: float | None = None) -> Trajectory:
    """``[trajectory]``: a known kind, only its own parameters, each valid; the centre.

    ``duration`` [s] is the problem's, which a recorded path must cover.
    """
    if tj.kind not in KINDS:
        raise problem_error(f"unknown kind '{tj.kind}'; {did_you_mean(tj.kind, KINDS)}"
                            f"allowed: {', '.join(KINDS)}", path, "trajectory.kind")
    allowed = KIND_PARAMS[tj.kind]
    for key in sorted({k for ks in KIND_PARAMS.values() for k in ks}):
        if getattr(tj, key) is not None and key not in allowed:
            ok = ", ".join(allowed) if allowed else "none"
            raise problem_error(f"not a parameter of kind '{tj.kind}'; its parameters: {ok}", path,
                                f"trajectory.{key}")
    center = np.asarray(tj.center, dtype=float) if tj.center is not None else tip0.copy()
    center = center + np.asarray(tj.offset, dtype=float)
    if tj.kind == "recorded":
        return _build_recorded(tj, center, path, duration)
    params: dict[str, Any] = {}
    for key in ("amplitude", "period", "phase", "radius", "scale", "u", "v"):
        val = getattr(tj, key)
        if val is None:
            continue
        fld = f"trajectory.{key}"
        arr = np.asarray(val, dtype=float)
        if key == "amplitude" and tj.kind == "sinusoid" and arr.shape != (3,):
            raise problem_error("must be an array of 3 amplitudes [m] (x, y, z)", path, fld)
        if key == "amplitude" and tj.kind == "figure_eight" and arr.ndim != 0:
            raise problem_error("must be one number [m] (the half-width of the figure eight)", path, fld)
        if key == "period":
            if tj.kind != "sinusoid" and arr.ndim != 0:
                raise problem_error(f"must be one number of seconds for kind '{tj.kind}'", path, fld)
            if np.any(arr <= 0):
                raise problem_error(f"must be positive seconds, got {describe_value(val)}", path, fld)
        if key in ("radius", "scale") and not arr > 0:
            raise problem_error(f"must be a positive length in metres, got {val}", path, fld)
        params[key] = arr.tolist() if arr.ndim else float(arr)
    if "u" in params or "v" in params:
        u = np.asarray(params.get("u", [1.0, 0.0, 0.0]))
        v = np.asarray(params.get("v", [0.0, 1.0, 0.0]))
        unit = abs(np.linalg.norm(u) - 1) <= 1e-3 and abs(np.linalg.norm(v) - 1) <= 1e-3
        if not unit or abs(u @ v) > 1e-3:
            raise problem_error("u and v must be orthonormal (unit length, u . v = 0) to within 1e-3",
                                path, "trajectory.u" if "u" in params else "trajectory.v")
    return Trajectory(tj.kind, center, params)


def _build_recorded(tj: TrajectorySection, center: np.ndarray, path: str | None,
              duration: float | None) -> Trajectory:
    """``kind = "recorded"``: the file, its transform into the robot frame, the smoothing.

    The params keep the absolute file path and its SHA-256 (so a run's metadata names
    exactly the data it followed), the smoothing, knots, scale and rotation.
    """
    if tj.file is None:
        raise problem_error("required for kind 'recorded': the samples file (CSV with header t,x,y,z "
                            "or NPZ with t and xyz), relative to the problem file", path, "trajectory.file")
    file = Path(tj.file).expanduser()
    if not file.is_absolute():
        file = (Path(path).parent if path is not None else Path.cwd()) / file
    file = file.resolve()
    smoothing = tj.smoothing if tj.smoothing is not None else "interpolate"
    if smoothing not in SMOOTHINGS:
        raise problem_error(f"unknown smoothing '{smoothing}'; {did_you_mean(smoothing, SMOOTHINGS)}"
                            f"allowed: {', '.join(SMOOTHINGS)}", path, "trajectory.smoothing")
    if smoothing == "least_squares" and tj.knots is None:
        raise problem_error("least_squares needs knots = the knot spacing in seconds", path,
                            "trajectory.knots")
    if tj.knots is not None:
        if smoothing != "least_squares":
            raise problem_error("only used with smoothing = 'least_squares'", path, "trajectory.knots")
        if not tj.knots > 0:
            raise problem_error(f"must be a positive knot spacing in seconds, got {tj.knots}", path,
                                "trajectory.knots")
    scale = 1.0 if tj.scale is None else float(tj.scale)
    if not scale > 0:
        raise problem_error(f"must be a positive factor (file units to metres), got {tj.scale}", path,
                            "trajectory.scale")
    R = np.eye(3) if tj.rotation is None else np.asarray(tj.rotation, dtype=float)
    if (np.max(np.abs(R @ R.T - np.eye(3))) > ROTATION_TOL
            or abs(np.linalg.det(R) - 1.0) > ROTATION_TOL):
        raise problem_error(f"must be a rotation (R R^T = I and det R = +1 to within {ROTATION_TOL:g}); "
                            f"det = {np.linalg.det(R):.6g}", path, "trajectory.rotation")
    placement = tj.placement if tj.placement is not None else "start"
    if placement not in PLACEMENTS:
        raise problem_error(f"unknown placement '{placement}'; allowed: {', '.join(PLACEMENTS)}", path,
                            "trajectory.placement")
    if placement == "absolute" and tj.center is not None:
        raise problem_error("not used with placement = 'absolute' (the samples place the path; move it "
                            "with offset)", path, "trajectory.center")
    t, _ = read_samples(file, where=path)
    span = float(t[-1] - t[0])
    if duration is not None and duration > span + 1e-9:
        raise problem_error(f"{file}: the recording covers {span:.6g} s (t = {t[0]:.6g} .. {t[-1]:.6g}), "
                            f"shorter than problem.duration = {duration:.6g} s", path, "trajectory.file")
    params: dict[str, Any] = {"file": str(file), "sha256": file_sha256(file),
                              "smoothing": smoothing, "scale": scale, "rotation": R.tolist(),
                              "placement": placement}
    if tj.knots is not None:
        params["knots"] = float(tj.knots)
    try:
        tr = Trajectory("recorded", np.zeros(3), params)
    except ProblemError as e:
        raise problem_error(str(e).split(": ", 1)[-1], path, e.field) from None
    if placement == "absolute" and tr.recording is not None:
        center = np.asarray(tj.offset, dtype=float) + scale * R @ tr.recording.x0
    return Trajectory("recorded", center, params)


def build_params(block: ParamsBlock, default: str, fld: str, dt: float, path: str | None) -> Weights:
    """``[params.qp]`` / ``[params.rnn]``: a known preset and its overrides.

    Each override is in [0, ``MAX_GAIN``] (beta > 0), h1 > 0, and the feedback gains
    satisfy ``k dt < MAX_FEEDBACK_DT`` (:mod:`toolkit.problem.bounds` says why).
    """
    name = block.preset if block.preset is not None else default
    if name not in PRESETS:
        raise problem_error(f"unknown preset '{name}'; {did_you_mean(name, list(PRESETS))}"
                            f"allowed: {', '.join(PRESETS)}", path, f"{fld}.preset")
    over = {}
    for k in PARAM_KEYS:
        v = getattr(block, "lambda_" if k == "lambda" else k)
        if v is None:
            continue
        if k == "beta" and not v > 0:
            raise problem_error(f"must be a positive gain, got {v}", path, f"{fld}.{k}")
        if v < 0:
            raise problem_error(f"must be a non-negative number, got {v}", path, f"{fld}.{k}")
        if v > MAX_GAIN:
            raise problem_error(f"must be at most {MAX_GAIN:g} (past it the tick QP cannot be "
                                f"solved to its tolerance in double precision), got {v:g}",
                                path, f"{fld}.{k}")
        if k in ("k1", "k2") and v * dt >= MAX_FEEDBACK_DT:
            raise problem_error(f"must satisfy {k} dt < {MAX_FEEDBACK_DT:g} (below "
                                f"{MAX_FEEDBACK_DT / dt:g} 1/s at dt = {dt:g} s): the tracking "
                                f"error e+ = (1 - {k} dt) e grows past it; got {v:g}",
                                path, f"{fld}.{k}")
        over[k] = v
    if block.t3 is not None:
        over["t3"] = block.t3
    w = preset(name, **over)
    if not w.h1 > 0:
        raise problem_error(f"must be positive (the joint-velocity weight keeps the QP strictly convex), "
                            f"got {w.h1}", path, f"{fld}.h1")
    return w


def build_dynamics(ds: DynamicsSection, dt: float, robot: Robot, path: str | None
              ) -> tuple[DynamicsSettings, Compliance]:
    """``[dynamics]``: known names, a physics step dividing dt, non-negative physics values.

    Per-joint values have the arm's n entries; the friction and armature defaults are the
    arm's (:func:`toolkit.model.rigid_body.default_friction_viscous`,
    :func:`toolkit.model.rigid_body.default_armature`). The dynamic regime needs a URDF with
    inertials and effort limits and, on an arm without 7 joints, its own K_N2 and K_D2.
    """
    nq = robot.nq

    for key, allowed in (("regime", REGIMES), ("feedback", FEEDBACKS), ("mode", MODES),
                         ("projector", PROJECTORS), ("integrator", INTEGRATORS),
                         ("rcm_reference", RCM_REFERENCES), ("feedforward", FEEDFORWARDS)):
        v = getattr(ds, key)
        if v not in allowed:
            raise problem_error(f"unknown value '{v}'; {did_you_mean(v, list(allowed))}allowed: "
                                f"{', '.join(allowed)}", path, f"dynamics.{key}")
    n = dt / ds.physics_dt if ds.physics_dt > 0 else 0.0
    if not ds.physics_dt > 0 or ds.physics_dt > dt or abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise problem_error(f"must be > 0 s and divide the control tick dt = {dt:g} s a whole number of "
                            f"times, got {ds.physics_dt:g}", path, "dynamics.physics_dt")

    def nonneg(v: Any, key: str, n: int | None = None) -> Any:
        """``v`` (n values, or one) in [0, ``MAX_DYNAMICS_VALUE``]."""
        a = per_joint_values(v, n, path, key) if n is not None else np.array([v], dtype=float)
        if np.any(a < 0):
            raise problem_error(f"must be >= 0, got {float(np.min(a)):g}", path, key)
        if np.any(a > MAX_DYNAMICS_VALUE):
            raise problem_error(f"must be at most {MAX_DYNAMICS_VALUE:g}, got {float(np.max(a)):g}",
                                path, key)
        return tuple(float(x) for x in a) if n is not None else float(a[0])

    d = DynamicsSettings()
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
            raise problem_error(str(e), path, "dynamics.regime") from None
        n_table = len(Compliance().K_N2)
        missing = [k for k in ("K_N2", "K_D2") if k not in gains]
        if nq != n_table and missing:
            raise problem_error(f"this {nq}-joint arm needs its own per-joint {' and '.join(missing)} "
                                f"({nq} values each; Table I's are for {n_table}-joint arms)", path,
                                f"dynamics.gains.{missing[0]}")
    db = ds.disturbances
    pre = "dynamics.disturbances."
    nonneg(db.incision_stiffness, pre + "incision_stiffness")
    nonneg(db.sensor_noise, pre + "sensor_noise")
    nonneg(db.delay_ticks, pre + "delay_ticks")
    if not db.mass_scale > 0:
        raise problem_error(f"must be > 0, got {db.mass_scale:g}", path, pre + "mass_scale")
    nonneg(db.mass_scale, pre + "mass_scale")
    if not max(abs(f) for f in db.tip_force) <= MAX_DYNAMICS_VALUE:
        raise problem_error(f"must be at most {MAX_DYNAMICS_VALUE:g} N per component, got "
                            f"{max(abs(f) for f in db.tip_force):g}", path, pre + "tip_force")

    dist = Disturbances(float(db.incision_stiffness), (db.tip_force[0], db.tip_force[1], db.tip_force[2]),
                        float(db.sensor_noise), int(db.noise_seed), int(db.delay_ticks),
                        float(db.mass_scale))
    settings = DynamicsSettings(ds.regime, ds.feedback, ds.mode, ds.projector,
                                   float(ds.physics_dt), ds.integrator, bool(ds.gravity), fv,
                                   bool(ds.saturate), tool_mass, arm, ds.rcm_reference, dist,
                                   feedforward=ds.feedforward)
    return settings, Compliance(**gains)
