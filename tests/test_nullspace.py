"""Task-priority controller: exact priorities, null-space projectors, damping, scaling."""

from __future__ import annotations

import numpy as np
import pytest

from problems import base_problem
from toolkit.core.exceptions import OptionError
from toolkit.methods.nullspace import damped_pinv, scale_into_box
from toolkit.methods.registry import make_method
from toolkit.sim.loop import run
from toolkit.tickqp import TickQPBuilder


def _state(pr):
    q = pr.q0 + np.array([0.01, -0.02, 0.0, 0.015, 0.0, -0.01, 0.0])  # tip and shaft off target
    return q, 0.7


def test_both_tasks_exact_and_manipulability_in_the_common_null_space():
    pr = base_problem()
    q, t = _state(pr)
    qp = TickQPBuilder(pr).build(q, t)
    J1, J2 = qp.info["J"], qp.info["J_rcm"]
    v1, v2 = qp.info["v_d"], qp.info["v_rcm"]
    m = make_method("nullspace", pr)
    sol = m.step(0, t, q)
    assert sol.extras["scale"] == 1.0
    assert np.max(np.abs(J1 @ sol.x - v1)) < 1e-12
    assert np.max(np.abs(J2 @ sol.x - v2)) < 1e-12
    # the manipulability term only moves inside null(J1) ∩ null(J2): changing k0 changes
    # q_dot but neither task velocity
    sol0 = make_method("nullspace", pr, k0=0.0).step(0, t, q)
    sol5 = make_method("nullspace", pr, k0=5.0).step(0, t, q)
    dx = sol5.x - sol0.x
    assert np.linalg.norm(dx) > 1e-3
    assert np.max(np.abs(J1 @ dx)) < 1e-12 and np.max(np.abs(J2 @ dx)) < 1e-12
    # and it increases manipulability to first order: grad mu . dx > 0
    grad_mu = float(qp.info["mu"]) * qp.info["grad_logmu"]
    assert grad_mu @ dx > 0
    assert sol.kkt_residual is None and not m.has_kkt


def test_task1_has_priority_over_task2():
    """With an RCM demand that conflicts with tracking (J2 replaced by a row of J1 with a
    different target), tracking stays exact and the RCM task gets the least-squares rest."""
    pr = base_problem()
    q, t = _state(pr)
    qp = TickQPBuilder(pr).build(q, t)
    J1, v1 = qp.info["J"], qp.info["v_d"]
    Jd, _, _ = damped_pinv(J1, 1e-9, 0.0)
    assert np.allclose(Jd, np.linalg.pinv(J1), atol=1e-12)
    J2 = np.vstack([J1[0], np.ones(7)])
    v2 = np.array([v1[0] + 1.0, 0.3])
    N1 = np.eye(7) - np.linalg.pinv(J1) @ J1
    x = Jd @ v1 + N1 @ np.linalg.pinv(J2 @ N1) @ (v2 - J2 @ Jd @ v1)
    assert np.max(np.abs(J1 @ x - v1)) < 1e-12
    assert abs((J2 @ x)[1] - 0.3) < 1e-12  # the compatible part of task 2 holds


def test_damping_acts_only_near_singularity():
    J = np.diag([1.0, 0.5, 0.01])
    Jd, smin, rho2 = damped_pinv(J, 0.02, 0.05)
    assert smin == pytest.approx(0.01)
    assert rho2 == pytest.approx((1 - 0.25) * 0.05**2)
    assert np.all(np.abs(Jd) <= 1 / 0.01)
    assert abs(Jd[2, 2]) < 0.5 * 100  # damped
    Jd2, _, r2 = damped_pinv(np.diag([1.0, 0.5, 0.1]), 0.02, 0.05)
    assert r2 == 0.0 and np.allclose(Jd2, np.diag([1.0, 2.0, 10.0]))


def test_uniform_scaling_keeps_direction_and_box():
    x = np.array([2.0, -1.0, 0.5, 0, 0, 0, 0.1])
    lb, ub = -np.ones(7), np.ones(7)
    y, s, clipped = scale_into_box(x, lb, ub)
    assert s == pytest.approx(0.5) and not clipped
    assert np.allclose(y, 0.5 * x)
    assert np.all(y <= ub) and np.all(y >= lb)
    y, s, clipped = scale_into_box(x, lb + 1.5, ub + 3)  # 0 outside the box: clip
    assert clipped and np.all(y >= lb + 1.5)


def test_closed_loop_scaling_with_tight_limits():
    pr = base_problem().with_(duration=0.3)
    free = run(pr, "nullspace")
    assert free.summary["tracking_error_max_m"] < 2e-5
    qd = pr.qd_max.copy()
    vmax = np.max(np.abs(free.series["qdot"]), axis=0)
    j = int(np.argmax(vmax))
    qd[j] = 0.7 * vmax[j]
    ticks = []
    res = run(pr.with_(qd_max=qd), "nullspace", on_tick=lambda k, s: ticks.append(s))
    assert res.summary["velocity_limit_violation_max_rad_s"] <= 1e-12
    scales = np.array([s.extras["scale"] for s in ticks])
    assert np.min(scales) < 1.0
    meta = make_method("nullspace", pr).meta()
    assert "scaling" in meta["limits_policy"]
    with pytest.raises(OptionError):
        make_method("nullspace", pr, limits="clip")


def test_paper_rcm_form_rank_deficiency_is_not_damped_as_a_singularity():
    """Regression: the paper RCM Jacobian has rank 2 by construction; treating its zero
    singular value as a singularity damped task 2 and left mm RCM errors."""
    pr = base_problem().with_(duration=0.2)
    a = run(pr.with_(rcm_form="paper"), "nullspace").summary
    b = run(pr, "nullspace").summary
    assert a["rcm_error_max_m"] < 1e-5
    assert a["rcm_error_max_m"] == pytest.approx(b["rcm_error_max_m"], rel=1e-3)
