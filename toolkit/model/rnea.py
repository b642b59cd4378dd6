r"""Rigid-body algorithms in CasADi SX on the model rcmkit parses: RNEA, CRBA, ABA, gravity.

The symbolic counterpart of Pinocchio's numeric algorithms on a
:class:`toolkit.model.rigid_body.DynamicsModel` (chain + tool body, armature), so that a whole
control tick (controller law and physics sub-steps) can be one generated and compiled CasADi
Function (:mod:`toolkit.sim.dynamics.compiled`). ``pinocchio.casadi`` is not part of the pin
wheel; these are the textbook recursions (Featherstone, *Rigid Body Dynamics Algorithms*, 2008:
RNEA §5.3, CRBA §6.2, ABA §7.3) written on the numbers Pinocchio parsed from the URDF:
per joint i the parent ``lambda(i)``, the fixed placement ``(R0_i, p0_i)`` of the joint frame in
the parent's and the unit axis ``a_i`` (constants), and per body the ten inertial parameters
(mass ``m``, first moment ``m c``, rotational inertia about the joint origin
``I_o = I_c - m [c]x [c]x``) and the armature ``I_a,i`` — numbers by default, or symbols, so
that one compiled Function serves every mass, inertia and armature a study varies.

Conventions are Pinocchio's: spatial vectors are ``(linear, angular)`` in the body (joint)
frame; the joint transform is ``liMi = (R0 R_a(q), p0)``; a motion goes from the parent to the
child as ``X v = (R^T (v - p x w), R^T w)`` and a force back as
``X^T f = (R f, p x R f + R n)``; a body's spatial inertia is
``[[m 1, -[m c]x], [[m c]x, I_o]]`` (the matrix of Pinocchio's
``I v = (m (v - c x w), I_c w + c x m (v - c x w))``). Every joint is revolute (bounded or
continuous, one angle each), with motion subspace ``S_i = (0, a_i)``. Gravity enters as the
base acceleration ``a_0 = -g``. External forces are spatial forces on the bodies, in their
local frames (as Pinocchio's ``fext``).

* RNEA: ``tau = M(q) qdd + C(q, qd) qd + g(q) - sum J_i^T f_ext,i``, armature included
  (``I_a qdd``);
* CRBA: ``M(q)`` from composite inertias, ``+ diag(I_a)``;
* ABA: ``qdd`` of ``M qdd + h = tau + sum J^T f_ext`` in O(n), the articulated inertia with
  ``D_i = S^T IA_i S + I_a,i``;
* :func:`cholesky_solve`: ``M^-1 B`` by a symbolic Cholesky factorisation (the controller's
  projectors need ``M^-1 J^T``).

The tests hold each of them to Pinocchio's (``pin.rnea``, ``pin.crba``, ``pin.aba``,
``pin.computeGeneralizedGravity``, ``pin.nonLinearEffects``, ``pin.computeMinverse``) to
1e-10 on four arms (LWR4+, panda, UR5, Kinova with continuous joints).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolkit.model.kinematics import rot_axis
from toolkit.model.rigid_body import GRAVITY, DynamicsModel

Vec = ca.SX  # (3,) or (6,)


def _skew(p: np.ndarray | ca.SX) -> ca.SX:
    x, y, z = p[0], p[1], p[2]
    return ca.vertcat(ca.horzcat(0, -z, y), ca.horzcat(z, 0, -x), ca.horzcat(-y, x, 0))


def _cross(a: ca.SX, b: ca.SX) -> ca.SX:
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@dataclass(frozen=True)
class Body:
    """The fixed numbers of one joint (its frame in the parent's, its axis), as Pinocchio parsed them."""

    parent: int  # index into the bodies list, -1 for the base
    R0: np.ndarray  # (3, 3) fixed rotation of the joint frame in the parent's
    p0: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit


#: Inertial parameters per body, in the joint frame: mass, first moment ``m c`` and the
#: rotational inertia about the joint origin ``I_o = I_c - m [c]x [c]x`` (xx, xy, yy, xz, yz, zz).
N_INERTIAL = 10


def inertial_parameters(dyn: DynamicsModel) -> np.ndarray:
    """The (10 n,) inertial parameters of every body of ``dyn`` (see :data:`N_INERTIAL`)."""
    out = []
    for j in range(1, dyn.model.njoints):
        Y = dyn.model.inertias[j]
        m, c, Ic = float(Y.mass), np.asarray(Y.lever, dtype=float), np.asarray(Y.inertia, dtype=float)
        C = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
        Io = Ic - m * C @ C
        out.append([m, *(m * c), Io[0, 0], Io[0, 1], Io[1, 1], Io[0, 2], Io[1, 2], Io[2, 2]])
    return np.asarray(out, dtype=float).ravel()


def spatial_inertia(pi: ca.SX) -> ca.SX:
    """The (6, 6) spatial inertia ``[[m I, -[h]x], [[h]x, I_o]]`` of 10 parameters (``h = m c``)."""
    m, h = pi[0], pi[1:4]
    H = _skew(h)
    Io = ca.vertcat(ca.horzcat(pi[4], pi[5], pi[7]), ca.horzcat(pi[5], pi[6], pi[8]),
                    ca.horzcat(pi[7], pi[8], pi[9]))
    return ca.vertcat(ca.horzcat(m * ca.SX.eye(3), -H), ca.horzcat(H, Io))


class RigidBodyTree:
    """Symbolic rigid-body dynamics of a :class:`DynamicsModel` (module docstring).

    Args:
        dyn: the model (its Pinocchio model's placements and axes are read; its inertias and
            armature unless given).
        gravity: gravity on (world ``(0, 0, -9.81)``) or off.
        params: (10 n,) inertial parameters (:func:`inertial_parameters`), symbolic or numeric;
            default ``dyn``'s.
        armature: (n,) armature, symbolic or numeric; default ``dyn``'s.
    """

    def __init__(self, dyn: DynamicsModel, gravity: bool = True, params: ca.SX | None = None,
                 armature: ca.SX | None = None):
        model = dyn.model
        chain = dyn.robot.chain
        if model.njoints - 1 != len(chain) or model.nv != len(chain):
            raise ValueError("the dynamics model's joints do not match the robot's chain")
        bodies = []
        for j in range(1, model.njoints):
            M0 = model.jointPlacements[j]
            bodies.append(Body(int(model.parents[j]) - 1, np.asarray(M0.rotation, dtype=float).copy(),
                               np.asarray(M0.translation, dtype=float).copy(),
                               np.asarray(chain[j - 1].axis, dtype=float).copy()))
        self.bodies = bodies
        self.n = n = len(bodies)
        self.gravity = np.array(GRAVITY if gravity else (0.0, 0.0, 0.0), dtype=float)
        pi = ca.SX(ca.DM(inertial_parameters(dyn))) if params is None else ca.SX(params)
        self._Y = [spatial_inertia(pi[N_INERTIAL * i:N_INERTIAL * (i + 1)]) for i in range(n)]
        arm = ca.DM(np.asarray(model.armature, dtype=float)) if armature is None else armature
        self._arm = [ca.SX(arm[i]) for i in range(n)]

    # ------------------------------------------------------------------ kinematics
    def joint_transforms(self, q: ca.SX) -> list[tuple[ca.SX, ca.SX]]:
        """``liMi`` (R (3, 3), p (3,)) of every joint at angles ``q``."""
        out = []
        for i, b in enumerate(self.bodies):
            R = ca.DM(b.R0) @ rot_axis(b.axis, q[i])
            out.append((R, ca.DM(b.p0)))
        return out

    def world_poses(self, q: ca.SX, X: list[tuple[ca.SX, ca.SX]] | None = None
                    ) -> list[tuple[ca.SX, ca.SX]]:
        """``oMi`` (R, p) of every joint frame in the world."""
        X = self.joint_transforms(q) if X is None else X
        out: list[tuple[ca.SX, ca.SX]] = []
        for i, b in enumerate(self.bodies):
            R, p = X[i]
            if b.parent < 0:
                out.append((R, p))
            else:
                Rp, pp = out[b.parent]
                out.append((Rp @ R, pp + Rp @ p))
        return out

    @staticmethod
    def _motion_to_child(R: ca.SX, p: ca.SX, v: Vec) -> Vec:
        lin, ang = v[:3], v[3:]
        return ca.vertcat(R.T @ (lin - _cross(p, ang)), R.T @ ang)

    @staticmethod
    def _force_to_parent(R: ca.SX, p: ca.SX, f: Vec) -> Vec:
        fl = R @ f[:3]
        return ca.vertcat(fl, _cross(p, fl) + R @ f[3:])

    @staticmethod
    def _X(R: ca.SX, p: ca.SX) -> ca.SX:
        """(6, 6) motion transform parent -> child."""
        Rt = R.T
        return ca.vertcat(ca.horzcat(Rt, -Rt @ _skew(p)), ca.horzcat(ca.SX.zeros(3, 3), Rt))

    @staticmethod
    def _mcross(v: Vec, m: Vec) -> Vec:
        """Motion cross product ``v x m``."""
        return ca.vertcat(_cross(v[3:], m[:3]) + _cross(v[:3], m[3:]), _cross(v[3:], m[3:]))

    @staticmethod
    def _fcross(v: Vec, f: Vec) -> Vec:
        """Force cross product ``v x* f``."""
        return ca.vertcat(_cross(v[3:], f[:3]), _cross(v[3:], f[3:]) + _cross(v[:3], f[:3]))

    def _S(self, i: int) -> ca.DM:
        return ca.DM(np.concatenate([np.zeros(3), self.bodies[i].axis]))

    def _a0(self) -> ca.DM:
        return ca.DM(np.concatenate([-self.gravity, np.zeros(3)]))

    def _fext(self, fext: dict[int, Vec] | None, i: int) -> Vec | None:
        return None if not fext else fext.get(i)

    # ------------------------------------------------------------------ algorithms
    def rnea(self, q: ca.SX, v: ca.SX, a: ca.SX, fext: dict[int, Vec] | None = None) -> ca.SX:
        """Inverse dynamics ``tau`` (n,): ``M a + C v + g - sum J^T f_ext`` (armature included).

        ``fext``: body index (0-based) -> spatial force (6,) in that body's frame.
        """
        X = self.joint_transforms(q)
        n = self.n
        vel: list[Vec] = []
        acc: list[Vec] = []
        f: list[Vec] = []
        for i, b in enumerate(self.bodies):
            R, p = X[i]
            S = self._S(i)
            vp = ca.SX.zeros(6) if b.parent < 0 else vel[b.parent]
            ap = self._a0() if b.parent < 0 else acc[b.parent]
            vJ = S * v[i]
            vi = self._motion_to_child(R, p, vp) + vJ
            ai = self._motion_to_child(R, p, ap) + S * a[i] + self._mcross(vi, vJ)
            vel.append(vi)
            acc.append(ai)
            Y = self._Y[i]
            fi = Y @ ai + self._fcross(vi, Y @ vi)
            fe = self._fext(fext, i)
            if fe is not None:
                fi = fi - fe
            f.append(fi)
        tau = [None] * n
        for i in reversed(range(n)):
            b = self.bodies[i]
            tau[i] = ca.dot(self._S(i), f[i]) + self._arm[i] * a[i]
            if b.parent >= 0:
                R, p = X[i]
                f[b.parent] = f[b.parent] + self._force_to_parent(R, p, f[i])
        return ca.vertcat(*tau)

    def gravity_torque(self, q: ca.SX) -> ca.SX:
        """``g(q)`` (n,) = RNEA at zero velocity and acceleration."""
        z = ca.SX.zeros(self.n)
        return self.rnea(q, z, z)

    def nonlinear_effects(self, q: ca.SX, v: ca.SX) -> ca.SX:
        """``h(q, v) = C(q, v) v + g(q)`` (n,) = RNEA at zero acceleration."""
        return self.rnea(q, v, ca.SX.zeros(self.n))

    def crba(self, q: ca.SX) -> ca.SX:
        """Joint-space inertia ``M(q)`` (n, n), symmetric, armature on the diagonal."""
        X = self.joint_transforms(q)
        n = self.n
        Ic = list(self._Y)
        for i in reversed(range(n)):
            b = self.bodies[i]
            if b.parent >= 0:
                Xi = self._X(*X[i])
                Ic[b.parent] = Ic[b.parent] + Xi.T @ Ic[i] @ Xi
        M = ca.SX.zeros(n, n)
        for i in range(n):
            F = Ic[i] @ self._S(i)
            M[i, i] = ca.dot(self._S(i), F) + self._arm[i]
            j = i
            while self.bodies[j].parent >= 0:
                F = self._force_to_parent(*X[j], F)
                j = self.bodies[j].parent
                M[i, j] = ca.dot(self._S(j), F)
                M[j, i] = M[i, j]
        return M

    def aba(self, q: ca.SX, v: ca.SX, tau: ca.SX, fext: dict[int, Vec] | None = None) -> ca.SX:
        """Forward dynamics ``qdd`` (n,) of ``M qdd + C v + g = tau + sum J^T f_ext`` (ABA)."""
        X = self.joint_transforms(q)
        n = self.n
        vel: list[Vec] = []
        c: list[Vec] = []
        IA: list[ca.SX] = []
        pA: list[Vec] = []
        for i, b in enumerate(self.bodies):
            R, p = X[i]
            S = self._S(i)
            vJ = S * v[i]
            vi = vJ if b.parent < 0 else self._motion_to_child(R, p, vel[b.parent]) + vJ
            vel.append(vi)
            c.append(self._mcross(vi, vJ))
            Y = self._Y[i]
            IA.append(Y)
            pi = self._fcross(vi, Y @ vi)
            fe = self._fext(fext, i)
            if fe is not None:
                pi = pi - fe
            pA.append(pi)
        U: list[ca.SX] = [None] * n  # type: ignore[list-item]
        Dinv: list[ca.SX] = [None] * n  # type: ignore[list-item]
        u: list[ca.SX] = [None] * n  # type: ignore[list-item]
        for i in reversed(range(n)):
            b = self.bodies[i]
            S = self._S(i)
            U[i] = IA[i] @ S
            D = ca.dot(S, U[i]) + self._arm[i]
            Dinv[i] = 1.0 / D
            u[i] = tau[i] - ca.dot(S, pA[i])
            if b.parent >= 0:
                Ia = IA[i] - (U[i] @ U[i].T) * Dinv[i]
                pa = pA[i] + Ia @ c[i] + U[i] * (u[i] * Dinv[i])
                Xi = self._X(*X[i])
                IA[b.parent] = IA[b.parent] + Xi.T @ Ia @ Xi
                pA[b.parent] = pA[b.parent] + Xi.T @ pa
        acc: list[Vec] = []
        qdd = [None] * n
        for i, b in enumerate(self.bodies):
            R, p = X[i]
            ap = self._a0() if b.parent < 0 else acc[b.parent]
            ai = self._motion_to_child(R, p, ap) + c[i]
            qdd[i] = (u[i] - ca.dot(U[i], ai)) * Dinv[i]
            acc.append(ai + self._S(i) * qdd[i])
        return ca.vertcat(*qdd)


def cholesky(A: ca.SX) -> ca.SX:
    """Lower-triangular ``L`` (n, n) with ``L L^T = A`` for a symmetric positive definite ``A``."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = ca.sqrt(s)
        L[j][j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / d
    out = ca.SX.zeros(n, n)
    for i in range(n):
        for j in range(i + 1):
            out[i, j] = L[i][j]
    return out


def cholesky_solve(A: ca.SX, B: ca.SX) -> ca.SX:
    """``A^-1 B`` for a symmetric positive definite ``A`` (n, n), B (n, m): forward + back substitution."""
    L = cholesky(A)
    n, m = B.shape
    cols = []
    for c in range(m):
        y = [None] * n
        for i in range(n):
            s = B[i, c]
            for k in range(i):
                s = s - L[i, k] * y[k]
            y[i] = s / L[i, i]
        x = [None] * n
        for i in reversed(range(n)):
            s = y[i]
            for k in range(i + 1, n):
                s = s - L[k, i] * x[k]
            x[i] = s / L[i, i]
        cols.append(ca.vertcat(*x))
    return ca.horzcat(*cols)
