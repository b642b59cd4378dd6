"""Interactive 3-D view of one or more runs: a self-contained HTML page built on meshcat.

``rcmkit view RUN.npz [RUN2.npz ...] [--html OUT.html]`` reads run files written by
``rcmkit run --out`` (:func:`toolkit.core.runfile.load_run`), rebuilds each run's robot from
the robot record in its meta (:func:`toolkit.apps.animate.robot_from_meta`: recorded URDF,
SHA-256 checked) and writes one HTML file that opens offline, without a server: meshcat's
three.js viewer bundle (``meshcat/viewer/dist/main.min.js``) is inlined, and the scene is a
list of meshcat commands (msgpack, base64) that the page replays, as meshcat's own static
export does. Scene, per run (one colour per run, legend at the top left):

* the robot's links: the URDF's visual meshes where it has them (Pinocchio's
  ``buildGeomFromUrdf``, meshes read by coal; ``meshes="collision"`` takes the collision
  geometry instead), else simple geometry: a cylinder from each joint origin to the next
  and a sphere at each joint (the shipped LWR4+ URDF has no meshes). Link placements are
  Pinocchio's forward kinematics (``updateGeometryPlacements``) of the full URDF model,
  with the run's joint angles on the chain and the locked joints at their recorded values;
* the tool shaft (shaft start ``r_{m-1}`` to tip ``r_m``, the ``tool_shaft_start`` and
  ``tool_tip`` frames of :mod:`toolkit.model.robot`), the trocar (a short sleeve along the
  mean shaft direction) and the incision (a translucent disc through the trocar point);
* the RCM error: a bar from the trocar point to the foot of the perpendicular on the shaft
  line, magnified by a power of ten chosen so that the largest error is drawn at most
  2 cm long (the factor is in the legend); its true length is the displayed RCM error;
* the desired tip path (black), the achieved tip path up to the current time, markers at
  the current desired and achieved tip;
* in the dynamic regime (the run holds ``q_ref``), the planned arm and tool as a translucent ghost.

Only the display is downsampled: the run's states at the display times (``fps`` per second
of run time, at most ``max_frames``; the nearest state at or before each time) become
keyframes of one three.js animation clip (position and quaternion tracks per moving part,
interpolated by three.js between keyframes). The readouts (t, tracking error, RCM error,
manipulability mu) are the run file's own per-state metrics at those states (recomputed by
:func:`toolkit.model.metrics.state_metrics` for a file without them). Each mesh is sent
once per robot and cloned in the page for every arm that uses it (runs and ghosts).
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.apps.animate import arm_points
from toolkit.core.exceptions import AnimateError, RobotError
from toolkit.model.robot import Robot

#: Okabe-Ito colours, one per run in order (colour-blind safe).
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442")
#: Display keyframes per second of run time, and the cap on keyframes of one page.
DEFAULT_FPS = 30.0
DEFAULT_MAX_FRAMES = 1200
#: Largest drawn length of the magnified RCM-error bar [m].
RCM_BAR_MAX_M = 0.02
MESH_KINDS = ("visual", "collision")


class ViewError(AnimateError):
    """A run file cannot be viewed (missing, not a run file, unknown robot, bad output)."""


# ---------------------------------------------------------------------------- robot geometry
@dataclass
class Part:
    """One rigid shape of an arm: a mesh (vertices, faces) or a primitive, in its own frame."""

    name: str
    kind: str  # "mesh", "box", "sphere", "cylinder" (meshcat's cylinder axis is y)
    dims: tuple[float, ...] = ()
    vertices: np.ndarray | None = None  # (nv, 3) float32
    faces: np.ndarray | None = None  # (nf, 3) uint32
    local: np.ndarray = field(default_factory=lambda: np.eye(4))  # shape frame in the part frame


class ArmGeometry:
    """The shapes of a robot's arm and their world placements at given joint angles.

    With URDF geometry, one part per Pinocchio geometry object, placed by
    ``updateGeometryPlacements`` on the full URDF model (the reduced model's chain angles
    copied in, locked joints at their recorded values). Without it, a cylinder per link
    between consecutive joint origins (base origin, the n joints, the flange) and a sphere
    at each joint, placed from the reduced model's joint origins.
    """

    def __init__(self, robot: Robot, meshes: str = "visual"):
        import pinocchio as pin

        self.robot = robot
        self.meshes = meshes
        self.source = "simple geometry (the URDF has no visual meshes)"
        self.parts: list[Part] = []
        self._full = self._geom = None
        try:
            full = pin.buildModelFromUrdf(robot.urdf_path)
            kind = pin.GeometryType.VISUAL if meshes == "visual" else pin.GeometryType.COLLISION
            geom = pin.buildGeomFromUrdf(full, robot.urdf_path, kind, package_dirs=_package_dirs(robot))
        except (RuntimeError, ValueError, OSError) as e:  # unreadable mesh: simple geometry
            geom, self.source = None, f"simple geometry (the URDF's {meshes} geometry: {e})"[:200]
        if geom is not None and geom.ngeoms:
            parts = [_part(go) for go in geom.geometryObjects]
            keep = [i for i, p in enumerate(parts) if p is not None]
            if keep:
                self._full, self._geom, self._keep = full, geom, keep
                self.parts = [parts[i] for i in keep]  # type: ignore[misc]
                self.source = f"the URDF's {meshes} geometry ({len(keep)} of {geom.ngeoms} shapes)"
                self._x0 = self._full_reference()
        if self._geom is None:
            n = robot.nq + 2  # world origin, n joints, flange
            radius = 0.035
            self.parts = ([Part(f"link{i}", "cylinder", (1.0, radius)) for i in range(n - 1)]
                          + [Part(f"joint{i}", "sphere", (radius * 1.25,)) for i in range(1, n - 1)])

    def _full_reference(self) -> np.ndarray:
        import pinocchio as pin

        full = self._full
        x = np.array(pin.neutral(full), dtype=float)
        for name, value in self.robot.lock:
            j = full.getJointId(name)
            iq, nq = full.idx_qs[j], full.nqs[j]
            x[iq:iq + nq] = [math.cos(value), math.sin(value)] if nq == 2 else [value]
        red = self.robot.pin_model
        self._map = [(red.idx_qs[j], full.idx_qs[full.getJointId(red.names[j])], red.nqs[j])
                     for j in range(1, red.njoints)]
        return x

    def placements(self, q: np.ndarray) -> list[np.ndarray]:
        """World placement (4, 4) of every part (shape frame) at joint angles ``q`` (n,)."""
        import pinocchio as pin

        x_red = self.robot.pin_configuration(q)
        if self._geom is not None:
            x = self._x0.copy()
            for ir, ifull, nq in self._map:
                x[ifull:ifull + nq] = x_red[ir:ir + nq]
            data, gdata = self._full.createData(), self._geom.createData()
            pin.forwardKinematics(self._full, data, x)
            pin.updateGeometryPlacements(self._full, data, self._geom, gdata)
            return [gdata.oMg[i].homogeneous @ p.local for i, p in zip(self._keep, self.parts)]
        pts = arm_points(self.robot, q)[0]
        return list(_segment(pts[:-1], pts[1:])) + list(_translations(pts[1:-1]))


def _package_dirs(robot: Robot) -> list[str]:
    """Folders ``package://`` URIs are resolved in: example-robot-data's share, the URDF's parents."""
    from toolkit.model.robot import example_robot_data_dir

    dirs = [str(p) for p in Path(robot.urdf_path).resolve().parents][:4]
    try:
        dirs.insert(0, str(example_robot_data_dir().parent.parent))
    except RobotError:
        pass
    return dirs


def _part(go: Any) -> Part | None:
    """A :class:`Part` of a Pinocchio geometry object (coal shape), None if not drawable."""
    import coal

    g, name = go.geometry, go.name
    if isinstance(g, coal.BVHModelBase):
        v = np.asarray(g.vertices(), dtype=np.float32)
        f = np.array([[t[0], t[1], t[2]] for t in (g.tri_indices(i) for i in range(g.num_tris))],
                     dtype=np.uint32).reshape(-1, 3)
        return Part(name, "mesh", vertices=v, faces=f) if len(v) and len(f) else None
    if isinstance(g, coal.Box):
        return Part(name, "box", tuple(2.0 * np.asarray(g.halfSide, dtype=float)))
    if isinstance(g, coal.Sphere):
        return Part(name, "sphere", (float(g.radius),))
    if isinstance(g, (coal.Cylinder, coal.Capsule)):
        local = np.eye(4)
        local[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # meshcat's y axis onto the shape's z
        return Part(name, "cylinder", (2.0 * float(g.halfLength), float(g.radius)), local=local)
    return None


def _segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Placements (..., 4, 4) of a unit-height y-axis cylinder stretched from ``a`` to ``b`` (..., 3).

    The y column carries the length (a scale, as three.js decomposes it); x and z are unit.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = b - a
    L = np.linalg.norm(d, axis=-1, keepdims=True)
    y = np.where(L > 1e-12, d / np.where(L > 1e-12, L, 1.0), [0.0, 0.0, 1.0])
    ref = np.where(np.abs(y[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    x = np.cross(y, ref)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    T = np.zeros(a.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = x, y * np.maximum(L, 1e-6), np.cross(x, y)
    T[..., :3, 3] = (a + b) / 2
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------- one run
@dataclass
class RunView:
    """What the page shows of one run, at the display frames."""

    label: str
    colour: str
    robot: Robot
    idx: np.ndarray  # (F,) state index shown at each display frame
    t: np.ndarray  # (F,) the states' times
    q: np.ndarray  # (F, n)
    q_ref: np.ndarray | None  # (F, n), dynamic regime
    tip: np.ndarray  # (F, 3)
    tip_des: np.ndarray  # (F, 3)
    shaft: np.ndarray  # (F, 2, 3) shaft start and tip
    rcm_point: np.ndarray  # (3,)
    tracking: np.ndarray  # (F,) [m]
    rcm: np.ndarray  # (F,) [m]
    mu: np.ndarray  # (F,)
    regime: str = "kinematic"
    meta: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # shown under the legend

    @property
    def foot(self) -> np.ndarray:
        """(F, 3) foot of the perpendicular from the trocar point on the shaft line."""
        a, b = self.shaft[:, 0], self.shaft[:, 1]
        d = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
        s = np.einsum("ij,ij->i", self.rcm_point - a, d)
        return a + s[:, None] * d


def display_times(durations: list[float], fps: float, max_frames: int) -> np.ndarray:
    """The common display timeline: ``fps`` frames per second of the longest run, capped."""
    T = max(max(durations), 0.0)
    n = int(min(max_frames, math.floor(T * fps + 1e-9) + 1))
    return np.linspace(0.0, T, max(n, 2)) if T > 0 else np.zeros(1)


def run_view(series: dict[str, np.ndarray], meta: dict, times: np.ndarray, label: str,
             colour: str, robot: Robot) -> RunView:
    """Sample a checked run at the display ``times`` (nearest state at or before each)."""
    from toolkit.model.kinematics import Kinematics
    from toolkit.model.metrics import state_metrics

    t = np.asarray(series["t"], dtype=float)
    q = np.asarray(series["q"], dtype=float)
    if q.shape[1] != robot.nq:
        raise ViewError(f"{label}: q has {q.shape[1]} joints, the robot {robot.name} has {robot.nq}")
    idx = np.clip(np.searchsorted(t, t[0] + times + 1e-9, side="right") - 1, 0, len(t) - 1)
    tip_des = np.asarray(series["tip_des"], dtype=float)[idx]
    r_rcm = np.asarray(series["rcm_point"], dtype=float)
    have = all(k in series and np.shape(series[k]) == t.shape
               for k in ("tracking_error", "rcm_error", "manipulability"))
    if have:
        m = {k: np.asarray(series[k], dtype=float)[idx]
             for k in ("tracking_error", "rcm_error", "manipulability")}
    else:
        m = state_metrics(Kinematics(robot), q[idx], r_rcm, tip_des)
    q_ref, notes = None, []
    if "q_ref" in series and np.shape(series["q_ref"]) == q.shape:
        q_ref = np.asarray(series["q_ref"], dtype=float)[idx]
        if not np.all(np.isfinite(q_ref)):  # no pose to draw: no ghost, and a note says so
            q_ref, notes = None, [f"{label}: q_ref is not finite at every frame, no planned arm"]
    shaft = np.array([arm_points(robot, qk)[1] for qk in q[idx]])
    return RunView(label=label, colour=colour, robot=robot, idx=idx, t=t[idx], q=q[idx],
                   q_ref=q_ref, tip=np.asarray(series["tip"], dtype=float)[idx], tip_des=tip_des,
                   shaft=shaft, rcm_point=r_rcm, tracking=m["tracking_error"], rcm=m["rcm_error"],
                   mu=m["manipulability"], regime=str(meta.get("regime") or "kinematic"), meta=meta,
                   notes=notes)


def run_label(meta: dict, path: str | Path | None = None) -> str:
    """The run's method (`` (dynamic)`` in the dynamic regime), else the file's stem."""
    m = meta.get("method")
    name = (m.get("method") or m.get("name")) if isinstance(m, dict) else m
    name = str(name or (Path(path).stem if path else "run"))
    return name + (" (dynamic)" if meta.get("regime") == "dynamic" else "")


# ---------------------------------------------------------------------------- meshcat commands
def _colour_int(hex_colour: str, mix: float = 0.0) -> int:
    """``#RRGGBB`` as an int, blended with light grey by ``mix`` in [0, 1]."""
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)], dtype=float)
    rgb = (1 - mix) * rgb + mix * 215.0
    r, g, b = (int(round(c)) for c in rgb)
    return (r << 16) | (g << 8) | b


def _pack(cmd: dict) -> str:
    import umsgpack

    return base64.b64encode(umsgpack.packb(cmd)).decode("ascii")


def _set_object(path: str, geometry: Any, material: Any, kind: str = "mesh") -> str:
    import meshcat.commands as mc
    import meshcat.geometry as mg
    from meshcat.path import Path as McPath

    obj = (mg.Line(geometry, material) if kind == "line" else mg.Mesh(geometry, material))
    return _pack(mc.SetObject(obj, path=McPath(tuple(p for p in path.split("/") if p))).lower())


def _set_property(path: str, key: str, value: Any) -> str:
    return _pack({"type": "set_property", "path": path, "property": key, "value": value})


def _set_transform(path: str, T: np.ndarray) -> str:
    return _pack({"type": "set_transform", "path": path, "matrix": [float(v) for v in T.T.ravel()]})


def _shape(part: Part) -> Any:
    import meshcat.geometry as mg

    if part.kind == "mesh":
        return mg.TriangularMeshGeometry(part.vertices, part.faces)
    if part.kind == "box":
        return mg.Box(list(part.dims))
    if part.kind == "sphere":
        return mg.Sphere(part.dims[0])
    return mg.Cylinder(part.dims[0], part.dims[1])


def _phong(colour: int, opacity: float = 1.0) -> Any:
    import meshcat.geometry as mg

    return mg.MeshPhongMaterial(color=colour, opacity=opacity, reflectivity=0.3)


def _track(times: np.ndarray, T: np.ndarray) -> list[dict]:
    """Position, quaternion and scale keyframe tracks of placements ``T`` (F, 4, 4)."""
    import umsgpack
    from scipy.spatial.transform import Rotation

    M = T[:, :3, :3]
    scale = np.linalg.norm(M, axis=1)  # column norms
    R = M / np.where(scale > 1e-12, scale, 1.0)[:, None, :]
    quat = Rotation.from_matrix(R).as_quat()  # (x, y, z, w), three.js order
    for k in range(1, len(quat)):  # sign continuity (three.js slerps the short way anyway)
        if np.dot(quat[k], quat[k - 1]) < 0:
            quat[k] = -quat[k]

    def arr(a: np.ndarray) -> Any:
        return umsgpack.Ext(0x17, np.ascontiguousarray(a, dtype=np.float32).tobytes())

    out = [{"name": ".position", "type": "vector3", "times": arr(times), "values": arr(T[:, :3, 3])},
           {"name": ".quaternion", "type": "quaternion", "times": arr(times), "values": arr(quat)}]
    if not np.allclose(scale, 1.0, atol=1e-6):
        out.append({"name": ".scale", "type": "vector3", "times": arr(times), "values": arr(scale)})
    return out


# ---------------------------------------------------------------------------- the scene
def _rcm_gain(runs: list[RunView]) -> float:
    """Power of ten (>= 1) that draws the largest RCM error at most :data:`RCM_BAR_MAX_M` long."""
    e = max((float(np.max(r.rcm[np.isfinite(r.rcm)])) for r in runs if np.isfinite(r.rcm).any()),
            default=0.0)
    return 1.0 if e <= 0 else float(10.0 ** max(0, math.floor(math.log10(RCM_BAR_MAX_M / e))))


def _line(path: str, pts: np.ndarray, colour: int) -> str:
    import meshcat.geometry as mg

    geom = mg.PointsGeometry(np.ascontiguousarray(pts.T, dtype=np.float32))
    return _set_object(path, geom, mg.LineBasicMaterial(color=colour, linewidth=2), kind="line")


def scene(runs: list[RunView], times: np.ndarray, meshes: str = "visual") -> dict[str, Any]:
    """The page's data: meshcat commands, mesh clones, the animation and the readouts.

    Paths: ``/robots/<r>/<part>`` the hidden template shapes of robot r (sent once),
    ``/runs/<k>/arm/<part>`` and ``/runs/<k>/ghost/<part>`` their clones,
    ``/runs/<k>/{tool,tip,goal,rcm_bar,path,ghost_tool}``, ``/desired/<k>``, ``/trocar/...``.
    """
    import meshcat.geometry as mg

    cmds: list[str] = []
    clones: list[dict] = []
    anims: list[dict] = []
    geoms: dict[tuple, tuple[str, ArmGeometry]] = {}
    gain = _rcm_gain(runs)
    desired_seen: list[np.ndarray] = []
    for k, r in enumerate(runs):
        key = r.robot.cache_key + (meshes,)
        if key not in geoms:
            arm = ArmGeometry(r.robot, meshes)
            base = f"/robots/{len(geoms)}"
            for i, p in enumerate(arm.parts):
                cmds.append(_set_object(f"{base}/{i}", _shape(p), _phong(0xCCCCCC)))
            cmds.append(_set_property(base, "visible", False))
            geoms[key] = (base, arm)
        base, arm = geoms[key]
        arms = [("arm", r.q, _colour_int(r.colour, 0.45), 1.0 if k == 0 else 0.55)]
        if r.q_ref is not None:
            arms.append(("ghost", r.q_ref, _colour_int(r.colour, 0.2), 0.22))
        for what, qs, colour, opacity in arms:
            T = np.array([arm.placements(qk) for qk in qs])  # (F, parts, 4, 4)
            for i in range(len(arm.parts)):
                dst = f"/runs/{k}/{what}/{i}"
                clones.append({"src": f"{base}/{i}", "dst": dst, "colour": colour, "opacity": opacity})
                anims.append({"path": dst, "clip": {"fps": 1, "name": "default",
                                                    "tracks": _track(times, T[:, i])}})
        colour = _colour_int(r.colour)
        cmds.append(_set_object(f"/runs/{k}/tool/shape", mg.Cylinder(1.0, 0.004), _phong(0x222222)))
        cmds.append(_set_object(f"/runs/{k}/tip/shape", mg.Sphere(0.006), _phong(colour)))
        cmds.append(_set_object(f"/runs/{k}/goal/shape", mg.Sphere(0.004), _phong(0x000000)))
        cmds.append(_set_object(f"/runs/{k}/rcm_bar/shape", mg.Cylinder(1.0, 0.0016), _phong(colour)))
        cmds.append(_line(f"/runs/{k}/path", r.tip, colour))
        if not any(d.shape == r.tip_des.shape and np.allclose(d, r.tip_des, atol=1e-6)
                   for d in desired_seen):
            cmds.append(_line(f"/desired/{len(desired_seen)}", r.tip_des, 0x000000))
            desired_seen.append(r.tip_des)
        foot = r.foot
        bar = r.rcm_point + gain * (foot - r.rcm_point)
        moving = {"tool": _segment(r.shaft[:, 0], r.shaft[:, 1]),
                  "rcm_bar": _segment(np.broadcast_to(r.rcm_point, bar.shape), bar),
                  "tip": _translations(r.tip), "goal": _translations(r.tip_des)}
        if r.q_ref is not None:  # the planned tool beside the true one
            plan = np.array([arm_points(r.robot, qk)[1] for qk in r.q_ref])
            cmds.append(_set_object(f"/runs/{k}/ghost_tool/shape", mg.Cylinder(1.0, 0.004),
                                    _phong(_colour_int(r.colour, 0.2), 0.3)))
            moving["ghost_tool"] = _segment(plan[:, 0], plan[:, 1])
        for name, T in moving.items():
            anims.append({"path": f"/runs/{k}/{name}", "clip": {"fps": 1, "name": "default",
                                                               "tracks": _track(times, T)}})
    cmds += _trocar(runs)
    cmds.append(_set_property("/Grid", "visible", False))  # meshcat's 20 m floor grid: clutter here
    animation = _pack({"type": "set_animation", "animations": anims,
                       "options": {"play": False, "repetitions": 1, "clampWhenFinished": True}})
    pts = np.vstack([np.vstack([arm_points(r.robot, r.q[j])[0] for j in (0, len(r.q) // 2, -1)])
                     for r in runs] + [r.tip_des for r in runs])
    return {
        "commands": cmds, "clones": clones, "animation": animation,
        "times": [round(float(x), 6) for x in times],
        "runs": [{"label": r.label, "colour": r.colour, "regime": r.regime, "ghost": r.q_ref is not None,
                  "t": _round(r.t, 6), "tracking_mm": _round(r.tracking * 1e3, 5),
                  "rcm_mm": _round(r.rcm * 1e3, 6), "mu": _round(r.mu, 5)} for r in runs],
        "rcm_gain": gain,
        "geometry": [arm.source for _, arm in geoms.values()] + [n for r in runs for n in r.notes],
        "look_at": [float(v) for v in runs[0].rcm_point],
        "bbox": [[float(v) for v in pts.min(axis=0)], [float(v) for v in pts.max(axis=0)]],
    }


def _translations(p: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(p), 1, 1))
    T[:, :3, 3] = p
    return T


def _round(a: np.ndarray, digits: int) -> list[float | None]:
    """``digits`` significant digits; a figure that does not exist (NaN, inf) becomes None."""
    return [float(f"{v:.{digits}g}") if math.isfinite(v) else None for v in np.asarray(a, dtype=float)]


def _trocar(runs: list[RunView]) -> list[str]:
    """Trocar sleeve (3 cm along the mean shaft direction) and incision disc at each trocar point."""
    import meshcat.geometry as mg

    out: list[str] = []
    seen: list[np.ndarray] = []
    for r in runs:
        if any(np.allclose(p, r.rcm_point) for p in seen):
            continue
        d = (r.shaft[:, 1] - r.shaft[:, 0]).mean(axis=0)
        d /= np.linalg.norm(d)
        base = f"/trocar/{len(seen)}"
        seen.append(r.rcm_point)
        out.append(_set_object(f"{base}/sleeve", mg.Cylinder(0.03, 0.009),
                               _phong(0x777777, 0.45)))
        out.append(_set_transform(f"{base}/sleeve", _segment_frame(r.rcm_point, d)))
        out.append(_set_object(f"{base}/incision", mg.Cylinder(0.002, 0.05),
                               _phong(0xE8B4A0, 0.35)))
        out.append(_set_transform(f"{base}/incision", _segment_frame(r.rcm_point, d)))
        out.append(_set_object(f"{base}/point", mg.Sphere(0.0025), _phong(0xC00000)))
        out.append(_set_transform(f"{base}/point", _translations(r.rcm_point[None])[0]))
    return out


def _segment_frame(centre: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """A rigid frame at ``centre`` whose y axis is ``direction`` (meshcat cylinders lie along y)."""
    T = _segment(centre - direction / 2, centre + direction / 2)
    return T


# ---------------------------------------------------------------------------- the page
def build_page(paths: list[str | Path], fps: float = DEFAULT_FPS,
               max_frames: int = DEFAULT_MAX_FRAMES, meshes: str = "visual",
               labels: list[str] | None = None, title: str | None = None) -> str:
    """The self-contained HTML page of the run files ``paths`` (one colour per run).

    Raises:
        ViewError: no run, a file that is not a run file, a robot that cannot be rebuilt,
            bad ``fps``, ``max_frames`` or ``meshes``.
    """
    from toolkit.apps.animate import robot_from_meta
    from toolkit.apps.view_page import render
    from toolkit.core import runfile

    if not paths:
        raise ViewError("give at least one run file")
    if not (fps > 0 and math.isfinite(fps)) or max_frames < 2:
        raise ViewError(f"fps must be positive and max_frames at least 2, got {fps}, {max_frames}")
    if meshes not in MESH_KINDS:
        raise ViewError(f"meshes must be one of {', '.join(MESH_KINDS)}, got '{meshes}'")
    loaded = [runfile.load_run(p, error=ViewError) for p in paths]
    times = display_times([float(s["t"][-1] - s["t"][0]) for s, _ in loaded], fps, max_frames)
    runs = []
    for k, ((series, meta), p) in enumerate(zip(loaded, paths)):
        try:
            robot = robot_from_meta(meta)
        except AnimateError as e:
            raise ViewError(f"{p}: {e}") from None
        label = labels[k] if labels and k < len(labels) else run_label(meta, p)
        runs.append(run_view(series, meta, times, label, PALETTE[k % len(PALETTE)], robot))
    data = scene(runs, times, meshes)
    problem = (loaded[0][1].get("problem") or {}).get("name", "")
    data["title"] = title or ("rcmkit view: " + ", ".join(r.label for r in runs)
                              + (f" on {problem}" if problem else ""))
    data["fps"] = float(fps)
    return render(data)


def write_page(paths: list[str | Path], out: str | Path, **kwargs: Any) -> Path:
    """Write :func:`build_page` to ``out`` atomically (an ``.html`` file)."""
    from toolkit.core.runfile import atomic_write_bytes

    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ViewError(f"--html must be an .html file, got '{out.name}'")
    html = build_page(paths, **kwargs)
    atomic_write_bytes(out, lambda f: f.write(html.encode("utf-8")), suffix=".html")
    return out
