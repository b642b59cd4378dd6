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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from toolkit.exceptions import ProblemError

KINDS = ("hold", "sinusoid", "circle", "figure_eight", "butterfly")


@dataclass
class Trajectory:
    """A desired tip path; ``expr(t)`` is symbolic, the numeric helpers evaluate it.

    Attributes:
        kind: one of :data:`KINDS`.
        center: (3,) start point c [m].
        params: the kind's parameters (see module docstring).
    """

    kind: str
    center: np.ndarray
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ProblemError(f"unknown kind '{self.kind}'; allowed: {', '.join(KINDS)}",
                               field="trajectory.kind")
        self.center = np.asarray(self.center, dtype=float).reshape(3)
        t = ca.SX.sym("t")
        x = self.expr(t)
        xd = ca.jacobian(x, t)
        xdd = ca.jacobian(xd, t)
        self._fn = ca.Function("xd", [t], [x, xd, xdd], ["t"], ["X", "Xd", "Xdd"])

    def _plane(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(self.params.get("u", [1.0, 0.0, 0.0]), dtype=float)
        v = np.asarray(self.params.get("v", [0.0, 1.0, 0.0]), dtype=float)
        return u, v

    def expr(self, t: ca.SX) -> ca.SX:
        """X_d(t) as a CasADi expression (3,)."""
        c = ca.DM(self.center)
        p = self.params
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
        """X_d, dX_d/dt, d2X_d/dt2 at time ``t`` [s], each (3,)."""
        X, Xd, Xdd = self._fn(float(t))
        return np.asarray(X).ravel(), np.asarray(Xd).ravel(), np.asarray(Xdd).ravel()

    def sample(self, times: np.ndarray) -> np.ndarray:
        """X_d at each time, (N, 3)."""
        f = self._fn.map(len(times))
        X = f(np.asarray(times, dtype=float).reshape(1, -1))[0]
        return np.asarray(X).T

    def max_acceleration(self, duration: float, n: int = 2001) -> float:
        """Largest |X_dd| [m/s^2] over [0, duration] on a uniform grid of ``n`` points."""
        times = np.linspace(0.0, duration, n)
        f = self._fn.map(n)
        Xdd = np.asarray(f(times.reshape(1, -1))[2])
        return float(np.max(np.linalg.norm(Xdd, axis=0)))
