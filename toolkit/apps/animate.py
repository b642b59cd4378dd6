"""GIF animation of a run: the arm, the tool, the trocar and the desired vs achieved tip path.

``rcmkit animate RUN_FILE [--out GIF] [--fps N] [--frames N]`` reads a run file written by
``rcmkit run --out`` (:func:`toolkit.core.runfile.save_series`, checked by
:func:`toolkit.core.runfile.load_run`), rebuilds the robot from the robot record in the file's
meta (:func:`toolkit.model.robot.robot_from_record`: the recorded absolute URDF path, checked
against its SHA-256, the flange frame, lock values and tool frame; never from a name, so a
URDF robot named like a built-in one is drawn as the URDF robot), computes the joint
origins, flange, shaft start and tool tip of every shown state with Pinocchio's forward
kinematics on the robot's model, and draws in 3-D with matplotlib (Agg):

* the arm as a polyline through the world origin, the n joint origins and the flange
  (n + 2 points), the tool shaft from its start ``r_{m-1}`` (flange + tool offset) along the
  tool axis to the tip, the trocar point;
* the whole desired tip path (dashed) and the achieved tip path up to the current time;
* the time, the tracking error and the RCM error (shaft-to-trocar distance, the run
  metric of :func:`toolkit.model.metrics.state_metrics`) in the title.

The GIF is written with :class:`matplotlib.animation.PillowWriter` into a temporary file
that is renamed at the end (:func:`toolkit.core.runfile.atomic_path`), so a failure leaves no
partial output.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.core import runfile
from toolkit.core.exceptions import AnimateError, RobotError
from toolkit.model.robot import TOOL_BASE_FRAME, TOOL_TIP_FRAME, Robot, robot_from_record


# ---------------------------------------------------------------------------- input
def load_run(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Load and check a run file (:func:`toolkit.core.runfile.load_run`): (series, meta).

    Raises:
        AnimateError: missing file, not a run file, missing or inconsistent arrays.
    """
    return runfile.load_run(path, error=AnimateError)


def robot_from_meta(meta: dict) -> Robot:
    """Rebuild the run's robot from its record (``meta["robot"]``, :meth:`Robot.record`).

    Raises:
        AnimateError: the meta has no robot record (a run file from before records), the
            recorded URDF is missing or changed since the run (SHA-256), or the record is
            malformed.
    """
    rec = meta.get("robot")
    if not isinstance(rec, dict):
        rec = (meta.get("problem") or {}).get("robot")
    if not isinstance(rec, dict):
        raise AnimateError(f"the run's meta has no robot record (robot = {meta.get('robot')!r}); "
                           "re-run the problem with this rcmkit to animate it")
    try:
        return robot_from_record(rec)
    except RobotError as e:
        raise AnimateError(f"cannot rebuild the run's robot '{rec.get('name')}': {e}") from None


# ---------------------------------------------------------------------------- geometry
def arm_points(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arm polyline (n + 2, 3) and tool shaft (2, 3) at joint angles ``q`` (n,).

    Pinocchio's forward kinematics on the robot's model: the arm's rows are the world origin,
    the origins of the n joint frames and the flange frame; the shaft's rows are its start
    ``r_{m-1}`` (the ``tool_shaft_start`` frame: flange + tool offset) and the tip (the
    ``tool_tip`` frame, ``r_{m-1} + L a`` along the tool axis a).
    """
    import pinocchio as pin

    model = robot.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, robot.pin_configuration(q))
    pts = [data.oMi[j].translation.copy() for j in range(model.njoints)]
    pts.append(data.oMf[model.getFrameId(robot.flange_frame)].translation.copy())
    shaft = np.array([data.oMf[model.getFrameId(TOOL_BASE_FRAME)].translation,
                      data.oMf[model.getFrameId(TOOL_TIP_FRAME)].translation])
    return np.array(pts), shaft


# ---------------------------------------------------------------------------- drawing
def _cube(ax: object, pts: np.ndarray, min_half: float) -> None:
    """Equal-scale 3-D limits around ``pts`` (half-width at least ``min_half`` [m])."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, min_half) * 1.1
    ax.set_xlim(mid[0] - half, mid[0] + half)  # type: ignore[attr-defined]
    ax.set_ylim(mid[1] - half, mid[1] + half)  # type: ignore[attr-defined]
    ax.set_zlim(mid[2] - half, mid[2] + half)  # type: ignore[attr-defined]
    ax.set_box_aspect((1, 1, 1))  # type: ignore[attr-defined]
    ax.set_xlabel("x [m]")  # type: ignore[attr-defined]
    ax.set_ylabel("y [m]")  # type: ignore[attr-defined]
    ax.set_zlabel("z [m]")  # type: ignore[attr-defined]


def animate(series: dict[str, np.ndarray], meta: dict, out: str | Path, fps: int = 20,
            frames: int = 100, robot: Robot | None = None, title: str | None = None) -> Path:
    """Write a GIF of a run.

    Args:
        series: the run's time series (t, q, tip, tip_des, rcm_point at least).
        meta: the run's meta (robot, tool_length, problem, method).
        out: output ``.gif`` path (parent folders are created).
        fps: frames per second of the GIF.
        frames: number of frames, evenly spaced over the run's states (at most one per state).
        robot: the robot (default: rebuilt from the robot record in ``meta``).
        title: title prefix (default: ``method on problem``).

    Returns:
        The GIF path.

    Raises:
        AnimateError: bad series, no robot record or a changed URDF (:func:`robot_from_meta`),
            or an output that is not a .gif.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import animation
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from toolkit.model.kinematics import Kinematics
    from toolkit.model.metrics import state_metrics

    out = Path(out)
    if out.suffix.lower() != ".gif":
        raise AnimateError(f"output must be a .gif file, got '{out.name}'")
    if fps < 1 or frames < 1:
        raise AnimateError(f"fps and frames must be positive, got fps={fps}, frames={frames}")
    runfile.check_run(series, meta, error=AnimateError)
    robot = robot or robot_from_meta(meta)
    q = np.asarray(series["q"], dtype=float)
    if q.shape[1] != robot.nq:
        raise AnimateError(f"q has {q.shape[1]} joints, the robot {robot.name} has {robot.nq}")
    t = np.asarray(series["t"], dtype=float)
    tip = np.asarray(series["tip"], dtype=float)
    tip_des = np.asarray(series["tip_des"], dtype=float)
    r_rcm = np.asarray(series["rcm_point"], dtype=float)
    idx = np.unique(np.linspace(0, len(q) - 1, min(frames, len(q))).round().astype(int))
    geo = [arm_points(robot, q[k]) for k in idx]
    rcm_err = state_metrics(Kinematics(robot), q[idx], r_rcm, tip_des[idx])["rcm_error"]  # (frames,)
    # Paths drawn with at most ~1500 points (a 20 s run at 1 kHz has 20001 states).
    sub = np.arange(0, len(q), max(1, len(q) // 1500))

    allp = np.vstack([np.vstack([g[0], g[1]]) for g in geo] + [tip_des, tip, r_rcm[None]])
    # Zoom box: the paths, the trocar and the part of the tool near them.
    zoom = np.vstack([tip_des, tip, r_rcm[None]])

    fig = Figure(figsize=(10.0, 5.2), dpi=90)
    FigureCanvasAgg(fig)
    ax_arm = fig.add_subplot(1, 2, 1, projection="3d")
    ax_zoom = fig.add_subplot(1, 2, 2, projection="3d")
    _cube(ax_arm, allp, 0.05)
    _cube(ax_zoom, zoom, 0.01)
    ax_arm.set_title("arm, tool and trocar", fontsize=9)
    ax_zoom.set_title("tip paths near the trocar (zoom)", fontsize=9)
    lines = []
    for ax in (ax_arm, ax_zoom):
        ax.plot(*tip_des[sub].T, ls="--", lw=1.0, color="#009E73", label="desired tip path")
        (achieved,) = ax.plot([], [], [], lw=1.4, color="#D55E00", label="achieved tip path")
        (arm,) = ax.plot([], [], [], "-o", lw=3.0, ms=4, color="#0072B2",
                         label="arm (joint origins)")
        (mount,) = ax.plot([], [], [], lw=1.0, color="#999999")  # flange -> shaft start
        (tool,) = ax.plot([], [], [], lw=2.0, color="#000000", label="tool shaft")
        ax.scatter(*r_rcm, marker="x", s=60, color="#CC79A7", label="trocar point")
        (tipdot,) = ax.plot([], [], [], "o", ms=4, color="#D55E00")
        lines.append((achieved, arm, mount, tool, tipdot))
    ax_arm.legend(loc="upper left", fontsize=8, frameon=False)
    head = title or f"{(meta.get('method') or {}).get('name', 'run')} on " \
                    f"{(meta.get('problem') or {}).get('name', '?')}"
    txt = fig.suptitle("", fontsize=10)

    def draw(j: int) -> None:
        k = idx[j]
        pts, shaft = geo[j]
        tp = shaft[1]
        mnt = np.vstack([pts[-1], shaft[0]])
        for achieved, arm, mount, tool, tipdot in lines:
            arm.set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])
            mount.set_data_3d(mnt[:, 0], mnt[:, 1], mnt[:, 2])
            tool.set_data_3d(shaft[:, 0], shaft[:, 1], shaft[:, 2])
            done = np.vstack([tip[sub[sub < k]], tip[k][None]])
            achieved.set_data_3d(done[:, 0], done[:, 1], done[:, 2])
            tipdot.set_data_3d([tp[0]], [tp[1]], [tp[2]])
        e = float(np.linalg.norm(tip[k] - tip_des[k])) * 1e3
        d = float(rcm_err[j]) * 1e3
        txt.set_text(f"{head}:  t = {t[k]:.3f} s,  |E_end| = {e:.3f} mm,  |E_rcm| = {d:.3f} mm")

    with runfile.atomic_path(out, suffix=".gif") as tmp:
        writer = animation.PillowWriter(fps=fps)
        with writer.saving(fig, str(tmp), dpi=90):
            for j in range(len(idx)):
                draw(j)
                writer.grab_frame()
    return out
