"""Exact symbolic kinematics of a 7-DoF robot with a straight tool, in CasADi SX.

Built from a :class:`toolkit.robot.Robot` by composing Pinocchio's numeric joint
placements with symbolic joint rotations, so every derivative below is exact (AD):

* flange pose ``T(q)`` (4, 4); tool tip ``f1(q) = p_flange + L z_flange`` (3,);
* ``J_T = df1/dq`` (3, 7) and the tensor ``h_i = dJ_T/dq_i`` (7 matrices (3, 7));
* ``mu = sqrt(det(J_T J_T^T))`` and ``grad log mu`` by AD **and** by the paper's
  construction ``(J_T <> h) psi`` of eqs. (16)-(18), ``psi = vec((J_T J_T^T)^-1)``;
* the RCM error in two forms (DESIGN §2.2), for a trocar point ``r_rcm`` (3,):
  ``paper``: eq. (2), ``(r_rcm - r_{m-1}) x (r_m - r_{m-1}) / d`` with ``d = |r_m - r_{m-1}|``
  (3 components, Jacobian of rank 2 on the shaft); ``tangent``: the components of
  ``r_rcm - r_{m-1}`` along the flange x and y axes (2 components, full rank);
* the distance from the trocar point to the shaft line (equal to the norm of either form).

``vec`` is column-major everywhere, as in the paper and in CasADi.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolkit.params import RcmForm
from toolkit.robot import Robot


def _rot_axis(axis: np.ndarray, angle: ca.SX) -> ca.SX:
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


def rcm_paper(p_flange: ca.SX, tip: ca.SX, r_rcm: ca.SX) -> ca.SX:
    """RCM error of eq. (2): ``(r_rcm - r_{m-1}) x (r_m - r_{m-1}) / |r_m - r_{m-1}|``, (3,)."""
    a = r_rcm - p_flange
    s = tip - p_flange
    return ca.cross(a, s) / ca.norm_2(s)


def rcm_tangent(R_flange: ca.SX, p_flange: ca.SX, r_rcm: ca.SX) -> ca.SX:
    """Tangent RCM error: ``r_rcm - r_{m-1}`` along the flange x and y axes, (2,)."""
    a = r_rcm - p_flange
    return ca.vertcat(ca.dot(R_flange[:, 0], a), ca.dot(R_flange[:, 1], a))


@dataclass(frozen=True)
class KinematicsOutputs:
    """Names and shapes of the fused kinematics Function's outputs (inputs: q (7,), r_rcm (3,))."""

    names: tuple[str, ...]
    shapes: dict[str, tuple[int, int]]


class Kinematics:
    """Symbolic kinematics of a :class:`Robot` (CasADi SX), plus numeric helpers.

    Attributes (CasADi SX expressions of the symbols ``q`` (7,) and ``r_rcm`` (3,)):
        T_flange (4, 4), p_flange (3,), R_flange (3, 3), tip (3,), J (3, 7), h (list of 7 (3, 7)),
        JJt (3, 3), mu (), psi (9,), grad_logmu (7,) by AD, grad_logmu_diamond (7,),
        diamond (7, 9), e_rcm[form], J_rcm[form], shaft_distance ().
    """

    def __init__(self, robot: Robot):
        self.robot = robot
        self.nq = robot.nq
        self.q = ca.SX.sym("q", self.nq)
        self.r_rcm = ca.SX.sym("r_rcm", 3)
        T = ca.SX.eye(4)
        for i, link in enumerate(robot.chain):
            T = T @ ca.SX(link.placement)
            T = T @ _homogeneous(_rot_axis(link.axis, self.q[i]), ca.SX.zeros(3, 1))
        T = T @ ca.SX(robot.flange_placement)
        self.T_flange = T
        self.R_flange = T[:3, :3]
        self.p_flange = T[:3, 3]
        self.tip = self.p_flange + robot.tool_length * self.R_flange[:, 2]
        self.J = ca.jacobian(self.tip, self.q)  # (3, 7)
        dvecJ = ca.jacobian(ca.vec(self.J), self.q)  # (21, 7): column i is vec(h_i)
        self.h = [ca.reshape(dvecJ[:, i], 3, self.nq) for i in range(self.nq)]
        self.JJt = self.J @ self.J.T
        self.det_JJt = ca.det(self.JJt)
        self.mu = ca.sqrt(self.det_JJt)
        self.logmu = 0.5 * ca.log(self.det_JJt)
        self.grad_logmu = ca.gradient(self.logmu, self.q)
        self.grad_mu = ca.gradient(self.mu, self.q)
        self.psi = ca.vec(ca.inv(self.JJt))
        self.diamond = diamond(self.J, self.h)  # (7, 9)
        self.grad_logmu_diamond = self.diamond @ self.psi
        self.e_rcm = {
            RcmForm.PAPER: rcm_paper(self.p_flange, self.tip, self.r_rcm),
            RcmForm.TANGENT: rcm_tangent(self.R_flange, self.p_flange, self.r_rcm),
        }
        self.J_rcm = {k: ca.jacobian(v, self.q) for k, v in self.e_rcm.items()}
        a = self.r_rcm - self.p_flange
        s = self.tip - self.p_flange
        self.shaft_distance = ca.norm_2(ca.cross(a, s)) / ca.norm_2(s)
        # Signed position of the trocar's foot along the shaft, from the flange [m].
        self.shaft_abscissa = ca.dot(a, s) / ca.norm_2(s)
        self._fn_cache: dict[str, ca.Function] = {}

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

        Inputs: ``q`` (7,), ``r_rcm`` (3,). Outputs: ``tip`` (3,), ``p_flange`` (3,),
        ``R_flange`` (3, 3), ``J`` (3, 7), ``mu`` (), ``grad_logmu`` (7,), ``psi`` (9,),
        ``diamond`` (7, 9), ``e_rcm`` (2,) or (3,), ``J_rcm`` (2, 7) or (3, 7),
        ``shaft_distance`` ().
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
                },
            )
        return self._fn_cache[key]

    def derivatives(self) -> ca.Function:
        """Function of ``(q, r_rcm)`` with the heavier derivative objects.

        Outputs: ``h`` (21, 7) whose column i is ``vec(h_i)``, ``grad_logmu`` (7,),
        ``grad_logmu_diamond`` (7,), ``J_rcm_paper`` (3, 7), ``J_rcm_tangent`` (2, 7).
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
            dict of numpy arrays: vectors as 1-D arrays ((3,), (7,), (9,)), matrices 2-D,
            scalars as 0-D arrays (``float(out["mu"])`` works).
        """
        r = np.zeros(3) if r_rcm is None else np.asarray(r_rcm, dtype=float)
        res = self.fused(rcm_form)(q=np.asarray(q, dtype=float), r_rcm=r)
        return {k: _to_numpy(v) for k, v in res.items()}

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        """Tool-tip position (3,) [m]."""
        return self.evaluate(q)["tip"]


def _to_numpy(v: ca.DM) -> np.ndarray:
    a = np.array(v.full())
    if a.shape == (1, 1):
        return a.reshape(())
    if a.shape[1] == 1:
        return a[:, 0]
    return a
