"""Exact symbolic kinematics of a serial robot (n >= 6 joints) with a straight tool, in CasADi SX.

Built from a :class:`toolkit.model.robot.Robot` by composing Pinocchio's numeric joint
placements with symbolic joint rotations (one angle per joint, continuous joints too),
so every derivative below is exact (AD). With ``a`` the tool axis and ``o`` the tool
offset in the flange frame (defaults ``a = +z``, ``o = 0``, the paper's tool):

* flange pose ``T(q)`` (4, 4); shaft start ``r_{m-1} = p_flange + R_flange o`` (3,);
  tool tip ``f1(q) = r_m = r_{m-1} + L R_flange a`` (3,);
* ``J_T = df1/dq`` (3, n) and the tensor ``h_i = dJ_T/dq_i`` (n matrices (3, n));
* ``mu = sqrt(max(det(J_T J_T^T), 0))`` and ``grad log mu`` (regularised by :data:`MU_EPS`,
  finite at exact singularities) by AD **and** by the paper's
  construction ``(J_T <> h) psi`` of eqs. (16)-(18), ``psi = vec((J_T J_T^T)^-1)``;
* the RCM error in two forms (DESIGN §2.2), for a trocar point ``r_rcm`` (3,):
  ``paper``: eq. (2), ``(r_rcm - r_{m-1}) x (r_m - r_{m-1}) / d`` with ``d = |r_m - r_{m-1}|``
  (3 components, Jacobian of rank 2 on the shaft); ``tangent``: the components of
  ``r_rcm - r_{m-1}`` along two unit axes ``u, v`` orthogonal to the tool axis
  (:func:`toolkit.model.robot.tangent_axes`; exactly the flange x and y axes for ``a = +z``),
  2 components, full rank;
* the distance from the trocar point to the shaft line (equal to the norm of either form)
  and the trocar's abscissa along the shaft from ``r_{m-1}``;
* the dexterity the tool keeps under the RCM constraint, ``mu_rcm``: the manipulability of
  ``J_T`` restricted to the null space of the RCM Jacobian ``J_r`` (tangent form, full rank
  2). With ``P_r = I - J_r^T (J_r J_r^T)^-1 J_r`` the orthogonal projector onto null(J_r)
  (``P_r = N N^T`` for any orthonormal basis N of it),
  ``mu_rcm = sqrt(det(J_T P_r J_T^T))``, computed as
  ``det(J_T J_T^T - C (G + MU_EPS^2 I)^-1 C^T)`` with ``C = J_T J_r^T`` (3, 2) and
  ``G = J_r J_r^T`` (2, 2) inverted in closed form: a rational function of the entries,
  smooth everywhere, so ``grad log mu_rcm`` (log regularised as for mu, :data:`MU_EPS`) is
  exact AD. The damping ``MU_EPS^2`` keeps the projector defined where the RCM constraint
  itself loses rank (e.g. the stretched LWR4+, whose joints 2, 4, 6 are then parallel); it
  changes mu_rcm by a relative ``~ MU_EPS^2 / lambda_min(G)`` (1e-10 at lambda_min = 0.01).
  Since ``P_r <= I``, ``mu_rcm <= mu``. The tangent form is used whatever form the QP's
  rows take: on the shaft both forms' Jacobians have the same null space (the paper form
  has rank 2 there), and a different pair of tangent axes multiplies ``J_r`` by a constant
  rotation, which leaves P_r unchanged. Built on first use (:attr:`Kinematics.mu_rcm`).

``p_flange`` is always the flange origin; ``shaft_start`` is ``r_{m-1}`` (the same point
when the tool offset is zero). ``vec`` is column-major everywhere, as in the paper and in
CasADi.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from toolkit.core.params import RcmForm
from toolkit.model.robot import Robot

#: Regularisation of the manipulability term T3: ``log mu`` is taken as
#: ``log(det(J J^T) + MU_EPS^2) / 2``, so ``grad log mu = grad det / (2 (det + MU_EPS^2))`` is
#: finite everywhere (0 at an exact singularity, where ``grad det`` vanishes too) instead of
#: 0/0. Away from singularities it is the exact gradient times ``det / (det + MU_EPS^2)``:
#: a relative change of ``MU_EPS^2 / mu^2`` (about 1e-11 at paper_sinusoid's mu = 0.35).
#: ``mu`` itself is unchanged (``sqrt(max(det, 0))``); the paper's construction
#: ``grad_logmu_diamond`` keeps the exact inverse (it is the check of the AD gradient).
MU_EPS = 1e-6


def rot_axis(axis: np.ndarray, angle: ca.SX) -> ca.SX:
    """Rotation matrix (3, 3) about a fixed unit ``axis`` by a symbolic ``angle`` (Rodrigues)."""
    x, y, z = (float(a) for a in axis)
    c, s = ca.cos(angle), ca.sin(angle)
    if (x, y, z) == (0.0, 0.0, 1.0):
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    if (x, y, z) == (1.0, 0.0, 0.0):
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if (x, y, z) == (0.0, 1.0, 0.0):
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    K = ca.DM([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return ca.DM.eye(3) + s * K + (1 - c) * (K @ K)


def _homogeneous(R: ca.SX, p: ca.SX) -> ca.SX:
    return ca.vertcat(ca.horzcat(R, p), ca.DM([[0, 0, 0, 1]]))


def diamond(J: ca.SX, h: list[ca.SX]) -> ca.SX:
    """The paper's ``J_T <> h`` of eq. (18): rows ``vec(h_i^T)^T (I_n kron J_T^T)``, (m, n^2)."""
    n = J.shape[0]
    K = ca.kron(ca.SX.eye(n), J.T)  # (n*m, n*n)
    rows = [ca.vec(hi.T).T @ K for hi in h]
    return ca.vertcat(*rows)


def frame_vector(R: ca.SX, v: np.ndarray) -> ca.SX:
    """``R @ v`` for a constant (3,) ``v``; a ±basis ``v`` picks the column exactly (no products)."""
    v = np.asarray(v, dtype=float)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        if np.array_equal(v, e):
            return R[:, k]
        if np.array_equal(v, -e):
            return -R[:, k]
    return R @ ca.DM(v)


def rcm_paper(p_flange: ca.SX, tip: ca.SX, r_rcm: ca.SX) -> ca.SX:
    """RCM error of eq. (2): ``(r_rcm - r_{m-1}) x (r_m - r_{m-1}) / |r_m - r_{m-1}|``, (3,).

    ``p_flange`` is the shaft start ``r_{m-1}`` (the flange origin when the tool offset is 0).
    """
    a = r_rcm - p_flange
    s = tip - p_flange
    return ca.cross(a, s) / ca.norm_2(s)


def rcm_tangent(R_flange: ca.SX, p_flange: ca.SX, r_rcm: ca.SX,
                axes: tuple[np.ndarray, np.ndarray] | None = None) -> ca.SX:
    """Tangent RCM error: ``r_rcm - r_{m-1}`` along two axes orthogonal to the tool, (2,).

    Args:
        R_flange: (3, 3) flange orientation.
        p_flange: (3,) the shaft start ``r_{m-1}`` (the flange origin when the tool offset is 0).
        r_rcm: (3,) trocar point.
        axes: the two unit axes (u, v) in the flange frame, orthogonal to the tool axis;
            default the flange x and y axes (tool along +z).
    """
    a = r_rcm - p_flange
    if axes is None:
        return ca.vertcat(ca.dot(R_flange[:, 0], a), ca.dot(R_flange[:, 1], a))
    u, v = axes
    return ca.vertcat(ca.dot(frame_vector(R_flange, u), a), ca.dot(frame_vector(R_flange, v), a))


@dataclass(frozen=True)
class KinematicsOutputs:
    """Names and shapes of the fused kinematics Function's outputs (inputs: q (n,), r_rcm (3,))."""

    names: tuple[str, ...]
    shapes: dict[str, tuple[int, int]]


class Kinematics:
    """Symbolic kinematics of a :class:`Robot` (CasADi SX), plus numeric helpers.

    Attributes (CasADi SX expressions of the symbols ``q`` (n,) and ``r_rcm`` (3,), n the
    robot's number of joints):
        T_flange (4, 4), p_flange (3,) the flange origin, R_flange (3, 3), shaft_start (3,)
        ``r_{m-1}``, tool_axis (3,) the tool axis in the world, tip (3,), J (3, n),
        h (list of n (3, n)), JJt (3, 3), mu (), psi (9,), grad_logmu (n,) by AD,
        grad_logmu_diamond (n,), diamond (n, 9), e_rcm[form], J_rcm[form],
        shaft_distance (), shaft_abscissa (); built on first use: JPJt (3, 3), mu_rcm (),
        logmu_rcm (), grad_logmu_rcm (n,) (module docstring).
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.nq = robot.nq
        self.q = ca.SX.sym("q", self.nq)
        self.r_rcm = ca.SX.sym("r_rcm", 3)
        T = ca.SX.eye(4)
        for i, link in enumerate(robot.chain):
            T = T @ ca.SX(link.placement)
            T = T @ _homogeneous(rot_axis(link.axis, self.q[i]), ca.SX.zeros(3, 1))
        T = T @ ca.SX(robot.flange_placement)
        self.T_flange = T
        self.R_flange = T[:3, :3]
        self.p_flange = T[:3, 3]
        offset = np.asarray(robot.tool_offset, dtype=float)
        # Shaft start r_{m-1}: the flange origin itself when there is no offset (same SX).
        self.shaft_start = (self.p_flange if not np.any(offset)
                            else self.p_flange + self.R_flange @ ca.DM(offset))
        self.tool_axis = frame_vector(self.R_flange, robot.tool_axis)
        self.tip = self.shaft_start + robot.tool_length * self.tool_axis
        self.J = ca.jacobian(self.tip, self.q)  # (3, n)
        dvecJ = ca.jacobian(ca.vec(self.J), self.q)  # (3n, n): column i is vec(h_i)
        self.h = [ca.reshape(dvecJ[:, i], 3, self.nq) for i in range(self.nq)]
        self.JJt = self.J @ self.J.T
        self.det_JJt = ca.det(self.JJt)
        # det(J J^T) >= 0 in exact arithmetic; at a singularity rounding can make it a tiny
        # negative number, whose square root would be NaN: mu = sqrt(max(det, 0)).
        det_pos = ca.fmax(self.det_JJt, 0.0)
        self.mu = ca.sqrt(det_pos)
        # Regularised log-manipulability (see MU_EPS): finite at an exact singularity.
        self.logmu = 0.5 * ca.log(det_pos + MU_EPS**2)
        self.grad_logmu = ca.gradient(self.logmu, self.q)
        self.grad_mu = ca.gradient(self.mu, self.q)
        self.psi = ca.vec(ca.inv(self.JJt))
        self.diamond = diamond(self.J, self.h)  # (n, 9)
        self.grad_logmu_diamond = self.diamond @ self.psi
        axes = robot.tangent_axes
        default_axes = (np.array_equal(axes[0], [1.0, 0.0, 0.0])
                        and np.array_equal(axes[1], [0.0, 1.0, 0.0]))
        self.e_rcm = {
            RcmForm.PAPER: rcm_paper(self.shaft_start, self.tip, self.r_rcm),
            RcmForm.TANGENT: rcm_tangent(self.R_flange, self.shaft_start, self.r_rcm,
                                         None if default_axes else axes),
        }
        self.J_rcm = {k: ca.jacobian(v, self.q) for k, v in self.e_rcm.items()}
        a = self.r_rcm - self.shaft_start
        s = self.tip - self.shaft_start
        self.shaft_distance = ca.norm_2(ca.cross(a, s)) / ca.norm_2(s)
        # Signed position of the trocar's foot along the shaft, from the shaft start r_{m-1} [m].
        self.shaft_abscissa = ca.dot(a, s) / ca.norm_2(s)
        self._fn_cache: dict[str, ca.Function] = {}

    # ------------------------------------------------------------------ dexterity under the RCM
    @cached_property
    def JPJt(self) -> ca.SX:
        """``J_T P_r J_T^T`` (3, 3), P_r the projector onto null(J_r) (module docstring)."""
        Jr = self.J_rcm[RcmForm.TANGENT]
        C = self.J @ Jr.T  # (3, 2)
        return self.JJt - C @ ca.inv_minor(Jr @ Jr.T + MU_EPS**2 * ca.SX.eye(2)) @ C.T

    @cached_property
    def mu_rcm(self) -> ca.SX:
        """``sqrt(max(det(J_T P_r J_T^T), 0))``: the manipulability left under the RCM."""
        return ca.sqrt(ca.fmax(ca.det(self.JPJt), 0.0))

    @cached_property
    def logmu_rcm(self) -> ca.SX:
        """``log(max(det(J_T P_r J_T^T), 0) + MU_EPS^2) / 2``, as :attr:`logmu` is for mu."""
        return 0.5 * ca.log(ca.fmax(ca.det(self.JPJt), 0.0) + MU_EPS**2)

    @cached_property
    def grad_logmu_rcm(self) -> ca.SX:
        """``grad log mu_rcm`` (n,) by AD."""
        return ca.gradient(self.logmu_rcm, self.q)

    # ------------------------------------------------------------------ functions
    def function(self, name: str, outputs: dict[str, ca.SX]) -> ca.Function:
        """A CasADi Function of ``(q, r_rcm)`` with named outputs."""
        return ca.Function(
            name, [self.q, self.r_rcm], list(outputs.values()), ["q", "r_rcm"], list(outputs)
        )

    def cached_function(self, name: str, outputs: Callable[[], dict[str, ca.SX]]) -> ca.Function:
        """:meth:`function` ``name`` with ``outputs()``, built at the first call, then reused."""
        if name not in self._fn_cache:
            self._fn_cache[name] = self.function(name, outputs())
        return self._fn_cache[name]

    def fused(self, rcm_form: RcmForm | str = RcmForm.TANGENT) -> ca.Function:
        """One CasADi Function with every per-tick kinematic quantity (one call per tick).

        Inputs: ``q`` (n,), ``r_rcm`` (3,). Outputs: ``tip`` (3,), ``p_flange`` (3,) the
        flange origin, ``R_flange`` (3, 3), ``J`` (3, n), ``mu`` (), ``grad_logmu`` (n,),
        ``psi`` (9,), ``diamond`` (n, 9), ``e_rcm`` (2,) or (3,), ``J_rcm`` (2, n) or (3, n),
        ``shaft_distance`` (), ``shaft_start`` (3,) ``r_{m-1}``.
        """
        rcm_form = RcmForm.parse(rcm_form)
        key = f"fused_{rcm_form}"
        if key not in self._fn_cache:
            self._fn_cache[key] = self.function(
                key,
                {
                    "tip": self.tip,
                    "p_flange": self.p_flange,
                    "R_flange": self.R_flange,
                    "J": self.J,
                    "mu": self.mu,
                    "grad_logmu": self.grad_logmu,
                    "psi": self.psi,
                    "diamond": self.diamond,
                    "e_rcm": self.e_rcm[rcm_form],
                    "J_rcm": self.J_rcm[rcm_form],
                    "shaft_distance": self.shaft_distance,
                    "shaft_start": self.shaft_start,
                },
            )
        return self._fn_cache[key]

    def derivatives(self) -> ca.Function:
        """Function of ``(q, r_rcm)`` with the heavier derivative objects.

        Outputs: ``h`` (3n, n) whose column i is ``vec(h_i)``, ``grad_logmu`` (n,),
        ``grad_logmu_diamond`` (n,), ``J_rcm_paper`` (3, n), ``J_rcm_tangent`` (2, n).
        """
        if "derivatives" not in self._fn_cache:
            self._fn_cache["derivatives"] = self.function(
                "derivatives",
                {
                    "h": ca.horzcat(*[ca.vec(hi) for hi in self.h]),
                    "grad_logmu": self.grad_logmu,
                    "grad_logmu_diamond": self.grad_logmu_diamond,
                    "J_rcm_paper": self.J_rcm[RcmForm.PAPER],
                    "J_rcm_tangent": self.J_rcm[RcmForm.TANGENT],
                },
            )
        return self._fn_cache["derivatives"]

    def sparsity(self, rcm_form: RcmForm | str = RcmForm.TANGENT) -> dict[str, ca.Sparsity]:
        """Sparsity patterns of the fused Function's outputs, by name."""
        f = self.fused(rcm_form)
        return {f.name_out(i): f.sparsity_out(i) for i in range(f.n_out())}

    # ------------------------------------------------------------------ numeric helpers
    def evaluate(
        self, q: np.ndarray, r_rcm: np.ndarray | None = None,
        rcm_form: RcmForm | str = RcmForm.TANGENT,
    ) -> dict[str, np.ndarray]:
        """Evaluate the fused Function numerically.

        Returns:
            dict of numpy arrays: vectors as 1-D arrays ((3,), (n,), (9,)), matrices 2-D,
            scalars as 0-D arrays (``float(out["mu"])`` works).
        """
        r = np.zeros(3) if r_rcm is None else np.asarray(r_rcm, dtype=float)
        res = self.fused(rcm_form)(q=np.asarray(q, dtype=float), r_rcm=r)
        return {k: to_numpy(v) for k, v in res.items()}

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        """Tool-tip position (3,) [m]."""
        return self.evaluate(q)["tip"]


def to_numpy(v: ca.DM) -> np.ndarray:
    """A CasADi value as numpy: a scalar 0-D, a column vector 1-D, a matrix 2-D."""
    a = np.array(v.full())
    if a.shape == (1, 1):
        return a.reshape(())
    if a.shape[1] == 1:
        return a[:, 0]
    return a
