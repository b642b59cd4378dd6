"""The joint-limit box on both of its sides, the controller's projector and the plant's friction.

Three checks a mutation probe showed missing, each against an independent computation:

* the tick box ``max(-qd_max, alpha (q_min - q)) <= q_dot <= min(qd_max, alpha (q_max - q))``
  (DESIGN §2.4) at states next to the lower and next to the upper position limit, where the
  alpha term is the active side, in every place rcmkit builds it: :func:`joint_box`, the
  tick QP (clear and compiled), the run's feasibility record and the status check of
  :meth:`Method.step`;
* the dynamically consistent null-space projector of the compliance controller:
  ``J M^-1 P = 0`` (a null-space torque causes no task acceleration) at random states,
  with ``M^-1`` from Pinocchio, in the Pinocchio law and in the compiled law the default
  plant path runs; the plain projector fails it (so the test tells them apart);
* viscous friction on the default plant path (the compiled physics sub-step): it acts as the
  torque ``-F_v q_dot``, sign and size, checked against the sub-step's own response to a torque.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tests.problems import base_problem
from toolkit.methods.base import LIMIT_TOL, Status, joint_box
from toolkit.methods.registry import make_method
from toolkit.tickqp import ReducedQPEvaluator, TickQPBuilder


def _independent_box(pr, q):
    lb = np.array([max(-v, pr.alpha * (lo - qi)) for v, lo, qi in zip(pr.qd_max, pr.q_min, q)])
    ub = np.array([min(v, pr.alpha * (hi - qi)) for v, hi, qi in zip(pr.qd_max, pr.q_max, q)])
    return lb, ub


def _near_limits(pr, side: str) -> np.ndarray:
    """q0 with joints 0, 2, 4 within 0.02 rad of their lower (or upper) position limit."""
    q = pr.q0.copy()
    for j in (0, 2, 4):
        q[j] = pr.q_min[j] + 0.02 if side == "lower" else pr.q_max[j] - 0.02
    return q


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_both_sides_of_the_box_carry_the_position_term(side):
    pr = base_problem()
    q, t = _near_limits(pr, side), 0.0
    lb, ub = _independent_box(pr, q)
    near = [0, 2, 4]
    bound = lb if side == "lower" else ub
    # the alpha term is what binds on the near side (0.2 rad/s, not qd_max)
    assert np.allclose(np.abs(bound[near]), pr.alpha * 0.02, rtol=0, atol=1e-12)
    assert np.all(np.abs(bound[near]) < 0.5 * pr.qd_max[near])
    jl, ju = joint_box(pr, q)
    np.testing.assert_array_equal(jl, lb)
    np.testing.assert_array_equal(ju, ub)
    clear = TickQPBuilder(pr).reduced(q, t)
    fast = ReducedQPEvaluator(pr).reduced_qp(q, t)
    for d in (clear, fast):
        np.testing.assert_allclose(d.lb, lb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(d.ub, ub, rtol=0, atol=1e-12)
    # the status check of every method uses the same box: just beyond either side of it
    m = make_method("nullspace", pr)
    for j in near:
        x = np.clip(np.zeros(7), lb, ub)
        x[j] = bound[j] + (-2 if side == "lower" else 2) * LIMIT_TOL
        assert m._box_violation(x, q) == pytest.approx(2 * LIMIT_TOL, rel=1e-6)
        x[j] = bound[j]
        assert m._box_violation(x, q) <= 1e-15


@pytest.mark.parametrize("side", ["lower", "upper"])
def test_a_qp_solution_next_to_a_limit_stays_on_the_position_side(side):
    pr = base_problem()
    q = _near_limits(pr, side)
    lb, ub = _independent_box(pr, q)
    d = TickQPBuilder(pr).reduced(q, 0.0)
    # the unconstrained-by-position optimum (box of qd_max only) goes past the alpha bound
    free = make_method("qp-quadprog", pr.with_(q_min=pr.q_min - 10, q_max=pr.q_max + 10))
    x_free = free.step(0, 0.0, q).x
    sol = make_method("qp-quadprog", pr).step(0, 0.0, q)
    assert np.all(sol.x >= lb - 1e-9) and np.all(sol.x <= ub + 1e-9)
    past = (x_free < lb - 1e-6) | (x_free > ub + 1e-6)
    if past.any() and sol.status is Status.OPTIMAL:  # then a bound of the alpha side is active
        active = (np.abs(sol.x - d.lb) < 1e-8) | (np.abs(sol.x - d.ub) < 1e-8)
        assert active.any()


# ---------------------------------------------------------------------------- projector
def _setup(projector: str):
    from toolkit.sim.dynamics.loop import build_setup

    pr = base_problem()
    return pr, build_setup(pr.robot, pr.r_rcm, rcm_form="tangent", projector=projector)


def _compiled_law(ctrl):
    from toolkit.sim.dynamics.compiled import _split, controller_sizes, controller_torque, controller_values

    n = ctrl.nv
    sym = [ca.SX.sym(s, n) for s in ("q", "v", "q_ref", "qd_ref", "qdd_ref")]
    nc = sum(k for _, k in controller_sizes(ctrl))
    C = ca.SX.sym("c", nc)
    f = ca.Function("law", [*sym, C], [controller_torque(ctrl, *sym, _split(C, controller_sizes(ctrl)))])
    vals = controller_values(ctrl)
    return lambda *a: np.asarray(f(*a, vals)).ravel()


@pytest.mark.parametrize("projector", ["dynamic", "plain"])
def test_dynamically_consistent_projector_leaves_the_tasks_unaccelerated(projector):
    pr, setup = _setup(projector)
    ctrl = setup.controller
    law = _compiled_law(ctrl)
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(6):
        q = rng.uniform(0.7 * pr.q_min, 0.7 * pr.q_max)
        Minv = ctrl.inverse_mass_matrix(q)  # Pinocchio's
        _, J, _, Jr = ctrl.kinematics(q)
        J12 = np.vstack([J, Jr])
        # the Pinocchio law's projectors
        P1 = ctrl._proj(J, Minv if projector == "dynamic" else None, False)
        P12 = ctrl._proj(J12, Minv if projector == "dynamic" else None, False)
        # the compiled law: a joint-damping torque K_D2 (qd_ref - v) with qd_ref - v in the
        # null space of the tasks, so only the projected third level differs
        N = np.linalg.svd(J12)[2][J12.shape[0]:].T  # (n, n - 5) basis of null(J12)
        dv = N @ rng.normal(size=N.shape[1])
        qd = rng.normal(scale=0.1, size=7)
        zero = np.zeros(7)
        dtau = law(q, qd + dv, q, qd, zero) - law(q, qd, q, qd, zero)
        assert np.linalg.norm(dtau) > 1e-3  # the damping acts
        rel = [np.linalg.norm(J @ Minv @ P1) / np.linalg.norm(J @ Minv),
               np.linalg.norm(J12 @ Minv @ P12) / np.linalg.norm(J12 @ Minv),
               np.linalg.norm(J12 @ Minv @ dtau) / np.linalg.norm(Minv @ dtau)]
        worst = max(worst, *rel)
    if projector == "dynamic":
        assert worst < 1e-9, worst
    else:  # the plain projector does leak into the task accelerations
        assert worst > 1e-2, worst


# ---------------------------------------------------------------------------- friction
def test_viscous_friction_on_the_default_plant_path_opposes_the_motion():
    from toolkit.sim.dynamics.compiled import (
        backend_default,
        plant_sizes,
        plant_values,
        substep_function,
        unsupported,
    )

    pr, setup = _setup("dynamic")
    plant = setup.plant
    assert backend_default() == "compiled" and unsupported(setup.controller, plant) is None
    assert str(plant.config.integrator) == "semi-implicit-euler" or "euler" in str(
        plant.config.integrator)
    fv = np.asarray(plant.fv, dtype=float)
    assert np.all(fv > 0)  # the arm's default friction
    sub = substep_function(plant)
    P = plant_values(plant)
    P0 = P.copy()
    i = sum(k for _, k in plant_sizes(plant)[:2])  # pi, armature, then friction
    P0[i:i + 7] = 0.0  # the same plant without friction
    rng = np.random.default_rng(2)
    h = plant.h
    for _ in range(4):
        q = rng.uniform(0.6 * pr.q_min, 0.6 * pr.q_max)
        v = rng.normal(scale=0.5, size=7)
        tau = rng.normal(scale=2.0, size=7)
        v_f = np.asarray(sub(q, v, tau, P)[1]).ravel()
        v_0 = np.asarray(sub(q, v, tau, P0)[1]).ravel()
        # the sub-step's response to a torque: columns of h M^-1 (semi-implicit Euler: exact)
        cols = [np.asarray(sub(q, v, tau + e, P0)[1]).ravel() - v_0 for e in np.eye(7)]
        hMinv = np.column_stack(cols)
        np.testing.assert_allclose(v_f - v_0, hMinv @ (-fv * v), rtol=1e-6, atol=1e-12)
        # and it dissipates: less kinetic energy than without friction
        M = np.linalg.inv(hMinv / h)
        assert v_f @ M @ v_f < v_0 @ M @ v_0
