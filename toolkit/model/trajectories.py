"""Desired tool-tip trajectories X_d(t) as CasADi expressions of time.

Each trajectory is symbolic in ``t`` so that X_d, its velocity and its acceleration come
from AD exactly (the VPRNN's ``l_dot`` needs ``X_dd``). Every kind starts at its
``center`` at t = 0 (the tip's position at q0 unless the problem says otherwise), so a
run that starts on target has zero initial tracking error.

Kinds (parameters in [m], [s], [rad]):

* ``hold``: ``X_d = c``.
* ``sinusoid``: ``X_d = c + a * (sin(2 pi t / T + phi) - sin(phi))`` per axis, with
  ``amplitude`` a (3,), ``period`` T (scalar or (3,)), ``phase`` phi (3,).
* ``circle``: radius ``radius``, ``period``, in the plane spanned by ``u`` and ``v``:
  ``X_d = c + r ((cos wt - 1) u + sin wt v)``.
* ``figure_eight``: ``X_d = c + a (sin wt u + 1/2 sin 2wt v)`` (a lemniscate of Gerono).
* ``butterfly``: Fay's butterfly curve scaled by ``scale``, ``tau = 2 pi t / period``,
  ``x = sin tau (e^cos tau - 2 cos 4 tau - sin^5(tau/12))``, ``y = cos tau (...)``,
  shifted so that it starts at c, in the (u, v) plane.
* ``recorded``: samples (t_i, x_i) read from a file (:func:`read_samples`), fitted by a
  cubic CasADi B-spline S (:func:`fit_spline`), mapped into the robot frame by a scale s
  and a rotation R (3x3, rows), and shifted so that it starts at c:
  ``X_d = c + s R (S(t_0 + t) - S(t_0))``. X_d's velocity and acceleration are AD
  derivatives of the fitted spline, exact for the fitted curve. Parameters: ``file``
  (absolute path), ``sha256`` (of the file; checked on every rebuild), ``smoothing``
  (``interpolate``: the not-a-knot cubic through every sample; ``least_squares``: the
  least-squares cubic on a uniform knot grid of spacing ``knots`` [s]), ``scale``,
  ``rotation``. The recording covers ``span = t_last - t_0`` seconds; beyond it the path
  holds its end point, and the numeric helpers refuse times past it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from toolkit.core.exceptions import ProblemError
from toolkit.core.files import file_sha256
from toolkit.model.samples import MAX_FILE_BYTES, read_samples

KINDS = ("hold", "sinusoid", "circle", "figure_eight", "butterfly", "recorded")

#: Smoothing choices of a recorded path (see :func:`fit_spline`).
SMOOTHINGS = ("interpolate", "least_squares")

#: Spline degree of a recorded path (cubic: X_d is C2, X_dd continuous).
DEGREE = 3

#: Most entries of the dense least-squares basis B (samples x knots) of :func:`fit_spline`
#: (2e7 doubles = 160 MB): 10^5 samples take knots of 1/200 of the span or coarser.
MAX_BASIS_ENTRIES = 20_000_000

#: Slack [s] allowed past the end of a recording (rounding of duration = n dt).
SPAN_TOL = 1.0e-9


# ---------------------------------------------------------------------------- recorded paths
def _bad(file: Path, cause: str, where: str | None, fld: str = "trajectory.file") -> ProblemError:
    return ProblemError(f"{file}: {cause}", path=where, field=fld)


def knot_grid(t: np.ndarray, knots: float) -> np.ndarray:
    """Uniform knot grid from t[0] to t[-1], spacing as close to ``knots`` [s] as fits."""
    n_int = max(1, int(round((t[-1] - t[0]) / knots)))
    return np.linspace(t[0], t[-1], n_int + 1)


def fit_spline(t: np.ndarray, xyz: np.ndarray, smoothing: str = "interpolate",
               knots: float | None = None) -> ca.Function:
    """A cubic CasADi B-spline ``S(t)`` (3,) fitted to samples (t (n,), xyz (n, 3)).

    ``interpolate``: ``casadi.interpolant(..., "bspline")`` on the sample times, the
    not-a-knot cubic through every sample. ``least_squares``: the same interpolant on a
    uniform grid g of spacing ``knots`` (:func:`knot_grid`); S is linear in its values
    V at g, ``S(t) = B(t) V``, and V minimises ``sum_i |B(t_i) V - x_i|^2`` (B: the same
    interpolant through unit values, one output per knot). Both are B-spline Functions that CasADi
    differentiates exactly (AD, SX or MX time) and can generate C code for.

    Raises:
        ValueError: unknown smoothing, missing or bad ``knots``, or a knot grid the
            samples cannot determine.
    """
    t = np.asarray(t, dtype=float)
    xyz = np.asarray(xyz, dtype=float).reshape(t.size, 3)
    opts = {"degree": [DEGREE]}
    if smoothing == "interpolate":
        return ca.interpolant("recorded", "bspline", [t.tolist()], xyz.ravel().tolist(), opts)
    if smoothing != "least_squares":
        raise ValueError(f"unknown smoothing '{smoothing}'; allowed: {', '.join(SMOOTHINGS)}")
    if knots is None or not knots > 0:
        raise ValueError("least_squares needs knots = a positive knot spacing in seconds")
    g = knot_grid(t, knots)
    if g.size * t.size > MAX_BASIS_ENTRIES:
        raise ValueError(f"knots = {knots:g} s gives {g.size} knots for {t.size} samples: a "
                         f"least-squares basis of {g.size * t.size:.3g} entries, more than "
                         f"{MAX_BASIS_ENTRIES:.0e}; use a spacing of at least "
                         f"{(t[-1] - t[0]) * t.size / MAX_BASIS_ENTRIES:.3g} s")
    if g.size < DEGREE + 1:
        raise ValueError(f"knots = {knots} s gives {g.size} knots over the {t[-1] - t[0]:.4g} s "
                         f"recording; a cubic needs at least {DEGREE + 1} (use <= "
                         f"{(t[-1] - t[0]) / DEGREE:.4g} s)")
    # The cardinal splines (value 1 at one knot, 0 at the others) as one vector output.
    basis = ca.interpolant("basis", "bspline", [g.tolist()], np.eye(g.size).ravel().tolist(),
                           opts)
    B = np.asarray(basis.map(t.size)(t.reshape(1, -1))).T  # (n, len(g))
    V, _, rank, _ = np.linalg.lstsq(B, xyz, rcond=None)
    if rank < g.size:
        raise ValueError(f"knots = {knots} s is too fine for the samples (some knot intervals "
                         "hold too few samples to fix the spline); use a larger spacing")
    return ca.interpolant("recorded", "bspline", [g.tolist()], V.ravel().tolist(), opts)


@dataclass(frozen=True)
class Recording:
    """A fitted recorded path: the spline S (file clock), first time t0, S(t0), span [s]."""

    spline: ca.Function
    t0: float
    x0: np.ndarray
    span: float


_RECORDINGS: dict[tuple, Recording] = {}


def load_recording(params: dict) -> Recording:
    """The fitted :class:`Recording` of a ``recorded`` path's params (cached per file hash).

    Raises:
        ProblemError: the file is unreadable or invalid, changed since its ``sha256`` was
            taken, or the smoothing is invalid.
    """
    if not params.get("file"):
        raise ProblemError("kind 'recorded' needs params['file'], the samples file",
                           field="trajectory.file")
    file = Path(params["file"])
    try:
        sha = file_sha256(file, max_bytes=MAX_FILE_BYTES)
    except OSError as e:
        raise _bad(file, f"cannot read the file ({e.strerror or e})", None) from None
    except ValueError as e:
        raise _bad(file, f"{e} for a samples file", None) from None
    if params.get("sha256") not in (None, sha):
        raise _bad(file, f"changed since the problem was loaded (sha256 {sha[:12]}... != "
                   f"{str(params['sha256'])[:12]}...)", None)
    smoothing = params.get("smoothing", "interpolate")
    knots = params.get("knots")
    key = (str(file), sha, smoothing, knots)
    if key not in _RECORDINGS:
        t, xyz = read_samples(file)
        try:
            S = fit_spline(t, xyz, smoothing, knots)
        except ValueError as e:
            raise ProblemError(str(e), field="trajectory.knots" if "knot" in str(e)
                               else "trajectory.smoothing") from None
        x0 = np.asarray(S(t[0])).ravel()
        _RECORDINGS[key] = Recording(S, float(t[0]), x0, float(t[-1] - t[0]))
    return _RECORDINGS[key]


@dataclass
class Trajectory:
    """A desired tip path; ``expr(t)`` is symbolic, the numeric helpers evaluate it.

    Attributes:
        kind: one of :data:`KINDS`.
        center: (3,) start point c [m].
        params: the kind's parameters (see module docstring).
        recording: the fitted samples (:class:`Recording`) of a ``recorded`` path, else None.
    """

    kind: str
    center: np.ndarray
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ProblemError(f"unknown kind '{self.kind}'; allowed: {', '.join(KINDS)}",
                               field="trajectory.kind")
        self.center = np.asarray(self.center, dtype=float).reshape(3)
        self.recording = load_recording(self.params) if self.kind == "recorded" else None
        t = ca.SX.sym("t")
        x = self.expr(t)
        xd = ca.jacobian(x, t)
        xdd = ca.jacobian(xd, t)
        self._fn = ca.Function("xd", [t], [x, xd, xdd], ["t"], ["X", "Xd", "Xdd"])

    def _plane(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(self.params.get("u", [1.0, 0.0, 0.0]), dtype=float)
        v = np.asarray(self.params.get("v", [0.0, 1.0, 0.0]), dtype=float)
        return u, v

    @property
    def span(self) -> float:
        """Time [s] the path is defined over from t = 0 (inf for the analytic kinds)."""
        return self.recording.span if self.recording is not None else math.inf

    def _check_times(self, last: float) -> None:
        if last > self.span + SPAN_TOL:
            raise ProblemError(f"t = {last:.6g} s is past the end of the recording "
                               f"{self.params.get('file')} ({self.span:.6g} s); shorten the run",
                               field="problem.duration")

    def expr(self, t: ca.SX) -> ca.SX:
        """X_d(t) as a CasADi expression (3,)."""
        c = ca.DM(self.center)
        p = self.params
        if self.recording is not None:
            rec = self.recording
            A = ca.DM(float(p.get("scale", 1.0))
                      * np.asarray(p.get("rotation", np.eye(3)), dtype=float))  # (3, 3)
            x_end = np.asarray(rec.spline(rec.t0 + rec.span)).ravel()
            inside = rec.spline(rec.t0 + t) - ca.DM(rec.x0)
            rel = ca.if_else(t <= rec.span, inside, ca.DM(x_end - rec.x0))
            return c + A @ rel
        if self.kind == "hold":
            return c + 0 * t
        if self.kind == "sinusoid":
            a = np.asarray(p.get("amplitude", [0.03, 0.0, 0.0]), dtype=float)
            T = np.broadcast_to(np.asarray(p.get("period", 5.0), dtype=float), (3,))
            phi = np.asarray(p.get("phase", [0.0, 0.0, 0.0]), dtype=float)
            comps = [a[i] * (ca.sin(2 * np.pi * t / T[i] + phi[i]) - np.sin(phi[i])) for i in range(3)]
            return c + ca.vertcat(*comps)
        u, v = self._plane()
        w = 2 * np.pi / float(p.get("period", 5.0))
        if self.kind == "circle":
            r = float(p.get("radius", 0.03))
            return c + r * ((ca.cos(w * t) - 1) * ca.DM(u) + ca.sin(w * t) * ca.DM(v))
        if self.kind == "figure_eight":
            amp = float(p.get("amplitude", 0.03))
            return c + amp * (ca.sin(w * t) * ca.DM(u) + 0.5 * ca.sin(2 * w * t) * ca.DM(v))
        # butterfly
        s = float(p.get("scale", 0.05))
        tau = w * t

        def radial(tt: ca.SX) -> ca.SX:
            return ca.exp(ca.cos(tt)) - 2 * ca.cos(4 * tt) - ca.sin(tt / 12) ** 5

        x = ca.sin(tau) * radial(tau)
        y = ca.cos(tau) * radial(tau)
        y0 = float(np.e - 2.0)
        return c + s * (x * ca.DM(u) + (y - y0) * ca.DM(v))

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X_d, dX_d/dt, d2X_d/dt2 at time ``t`` [s], each (3,).

        Raises:
            ProblemError: ``t`` is past the end of a recorded path.
        """
        self._check_times(float(t))
        X, Xd, Xdd = self._fn(float(t))
        return np.asarray(X).ravel(), np.asarray(Xd).ravel(), np.asarray(Xdd).ravel()

    def sample(self, times: np.ndarray) -> np.ndarray:
        """X_d at each time, (N, 3).

        Raises:
            ProblemError: a time is past the end of a recorded path.
        """
        if len(times):
            self._check_times(float(np.max(times)))
        f = self._fn.map(len(times))
        X = f(np.asarray(times, dtype=float).reshape(1, -1))[0]
        return np.asarray(X).T

    def max_acceleration(self, duration: float, n: int = 2001) -> float:
        """Largest |X_dd| [m/s^2] over [0, duration] on a uniform grid of ``n`` points.

        Raises:
            ProblemError: ``duration`` is past the end of a recorded path.
        """
        self._check_times(float(duration))
        times = np.linspace(0.0, duration, n)
        f = self._fn.map(n)
        Xdd = np.asarray(f(times.reshape(1, -1))[2])
        return float(np.max(np.linalg.norm(Xdd, axis=0)))
