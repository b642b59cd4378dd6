"""Exact CasADi kinematics against Pinocchio, finite differences and the paper's identities."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from toolkit.core.exceptions import ProblemError
from toolkit.model.kinematics import MU_EPS, Kinematics
from toolkit.model.robot import lwr4p, panda


@pytest.fixture(scope="module", params=["lwr4p", "panda"])
def kin(request):
    robot = lwr4p() if request.param == "lwr4p" else panda()
    return Kinematics(robot)


@pytest.fixture(scope="module")
def lwr():
    return Kinematics(lwr4p())


def random_qs(robot, n, seed=0, margin=0.0):
    rng = np.random.default_rng(seed)
    return [robot.random_configuration(rng, margin) for _ in range(n)]


def test_tip_and_jacobian_match_pinocchio(kin):
    for q in random_qs(kin.robot, 100, seed=3):
        out = kin.evaluate(q)
        tip, J = kin.robot.pin_tip(q)
        assert np.max(np.abs(out["tip"] - tip)) <= 1e-12
        assert np.max(np.abs(out["J"] - J)) <= 1e-12


def test_flange_pose_matches_pinocchio(kin):
    f = kin.function("T", {"T": kin.T_flange})
    for q in random_qs(kin.robot, 20, seed=4):
        np.testing.assert_allclose(np.array(f(q, np.zeros(3))), kin.robot.pin_flange(q), atol=1e-12)


def central_diff(fun, q, eps=1e-6):
    cols = []
    for i in range(len(q)):
        dq = np.zeros_like(q)
        dq[i] = eps
        cols.append((fun(q + dq) - fun(q - dq)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_jacobians_against_finite_differences(lwr):
    r = np.array([0.5, -0.2, 0.4])
    deriv = lwr.derivatives()
    for q in random_qs(lwr.robot, 10, seed=5, margin=0.2):
        out = lwr.evaluate(q, r)
        J_fd = central_diff(lambda x: lwr.evaluate(x, r)["tip"], q)
        np.testing.assert_allclose(out["J"], J_fd, atol=1e-8)
        d = deriv(q=q, r_rcm=r)
        h = np.array(d["h"])  # (21, 7), column i = vec(h_i)
        vecJ_fd = central_diff(lambda x: lwr.evaluate(x, r)["J"].ravel(order="F"), q)
        np.testing.assert_allclose(h, vecJ_fd, atol=1e-7)
        g_fd = central_diff(lambda x: np.log(float(lwr.evaluate(x, r)["mu"])), q)
        np.testing.assert_allclose(out["grad_logmu"], g_fd, atol=1e-7)
        for form in ("paper", "tangent"):
            e = lambda x, f=form: lwr.evaluate(x, r, f)["e_rcm"]  # noqa: E731
            np.testing.assert_allclose(np.array(d[f"J_rcm_{form}"]), central_diff(e, q), atol=1e-8)


def test_diamond_formula_equals_ad_gradient_of_log_mu(kin):
    deriv = kin.derivatives()
    for q in random_qs(kin.robot, 50, seed=6, margin=0.1):
        d = deriv(q=q, r_rcm=np.zeros(3))
        g_ad = np.array(d["grad_logmu"]).ravel()
        # The AD gradient is of the regularised log(det + MU_EPS^2) / 2: exactly the paper's
        # gradient of log mu times det / (det + MU_EPS^2).
        det = float(kin.evaluate(q)["mu"]) ** 2
        g_paper = np.array(d["grad_logmu_diamond"]).ravel() * det / (det + MU_EPS**2)
        assert np.max(np.abs(g_ad - g_paper)) <= 1e-10 * max(1.0, np.max(np.abs(g_ad)))


def test_mu_is_sqrt_det_and_mu_dot_identity(lwr):
    rng = np.random.default_rng(7)
    for q in random_qs(lwr.robot, 10, seed=8, margin=0.2):
        out = lwr.evaluate(q)
        J = out["J"]
        assert float(out["mu"]) == pytest.approx(np.sqrt(np.linalg.det(J @ J.T)), rel=1e-12)
        # mu_dot = mu qdot^T grad log mu (DESIGN §2.3), checked along a random direction.
        qd = rng.normal(size=7)
        eps = 1e-6
        mu_p = float(lwr.evaluate(q + eps * qd)["mu"])
        mu_m = float(lwr.evaluate(q - eps * qd)["mu"])
        assert (mu_p - mu_m) / (2 * eps) == pytest.approx(float(out["mu"]) * qd @ out["grad_logmu"], rel=1e-6)


def test_rcm_rank_on_the_shaft(lwr):
    deriv = lwr.derivatives()
    for q in random_qs(lwr.robot, 10, seed=9, margin=0.3):
        out = lwr.evaluate(q)
        # Trocar on the shaft, 0.1 m above the tip.
        axis = (out["tip"] - out["p_flange"]) / np.linalg.norm(out["tip"] - out["p_flange"])
        r = out["tip"] - 0.1 * axis
        d = deriv(q=q, r_rcm=r)
        Jp = np.array(d["J_rcm_paper"])
        Jt = np.array(d["J_rcm_tangent"])
        assert np.linalg.matrix_rank(Jp, tol=1e-9) == 2
        assert np.linalg.matrix_rank(np.vstack([out["J"], Jp]), tol=1e-9) == 5
        assert np.linalg.matrix_rank(Jt, tol=1e-9) == 2  # full row rank (2 rows)
        assert np.linalg.matrix_rank(np.vstack([out["J"], Jt]), tol=1e-9) == 5  # 5 rows, full


def test_both_rcm_forms_give_the_shaft_distance(lwr):
    rng = np.random.default_rng(10)
    for q in random_qs(lwr.robot, 30, seed=11, margin=0.1):
        r = rng.uniform(-0.8, 0.8, 3)
        out_p = lwr.evaluate(q, r, "paper")
        out_t = lwr.evaluate(q, r, "tangent")
        # Independent geometry: distance from r to the line through flange and tip.
        a, b = out_p["p_flange"], out_p["tip"]
        u = (b - a) / np.linalg.norm(b - a)
        w = r - a
        dist = np.linalg.norm(w - (w @ u) * u)
        assert np.linalg.norm(out_p["e_rcm"]) == pytest.approx(dist, rel=1e-12, abs=1e-14)
        assert np.linalg.norm(out_t["e_rcm"]) == pytest.approx(dist, rel=1e-12, abs=1e-14)
        assert float(out_t["shaft_distance"]) == pytest.approx(dist, rel=1e-12, abs=1e-14)


def test_fused_function_is_one_call_with_documented_shapes(lwr):
    f = lwr.fused("tangent")
    assert isinstance(f, ca.Function)
    assert f.n_in() == 2
    shapes = {f.name_out(i): f.size_out(i) for i in range(f.n_out())}
    assert shapes["J"] == (3, 7) and shapes["diamond"] == (7, 9) and shapes["J_rcm"] == (2, 7)
    assert lwr.fused("paper").size_out(f.index_out("J_rcm")) == (3, 7)
    sp = lwr.sparsity()
    assert sp["J"].shape == (3, 7)
    # On the LWR4+ the tool lies on joint 7's axis, so the tip does not depend on q7.
    for q in random_qs(lwr.robot, 5, seed=12):
        assert np.max(np.abs(lwr.evaluate(q)["J"][:, 6])) <= 1e-15
    out = lwr.evaluate(np.zeros(7))
    assert out["tip"].shape == (3,) and out["mu"].shape == ()


def test_unknown_rcm_form(lwr):
    with pytest.raises(ProblemError, match="unknown RCM form"):
        lwr.fused("cross")


def test_paper_rcm_rows_are_rank_deficient_everywhere(lwr):
    """[J; J_rcm_paper] has rank <= 5 at every state, not only on the shaft.

    With w = r_rcm - tip and z the shaft axis, J_rcm = [z]x J - [w]x J_z (J_z = dz/dq), and
    [w]x has rank 2: the six rows span at most 3 + 2 dimensions. Off the shaft the
    feedback's right-hand side is then generally inconsistent with them (no exact q_dot).
    """
    rng = np.random.default_rng(13)
    deriv = lwr.derivatives()
    for q in random_qs(lwr.robot, 20, seed=14, margin=0.2):
        r = rng.uniform(-0.8, 0.8, 3)
        out = lwr.evaluate(q, r, "paper")
        assert float(np.linalg.norm(out["e_rcm"])) > 1e-3  # off the shaft
        Jp = np.array(deriv(q=q, r_rcm=r)["J_rcm_paper"])
        s = np.linalg.svd(np.vstack([out["J"], Jp]), compute_uv=False)
        assert s[4] > 1e-6 * s[0] and s[5] <= 1e-12 * s[0]


def test_default_tool_shaft_starts_at_the_flange_origin(kin):
    """With tool_axis +z and no offset, shaft_start is p_flange and tip is p + L z."""
    assert kin.shaft_start is kin.p_flange
    for q in random_qs(kin.robot, 5, seed=15):
        out = kin.evaluate(q)
        np.testing.assert_array_equal(out["shaft_start"], out["p_flange"])
        L = kin.robot.tool_length
        np.testing.assert_allclose(out["tip"], out["p_flange"] + L * out["R_flange"][:, 2], atol=1e-15)


# ---------------------------------------------------------------- mu_rcm: dexterity under the RCM
def _mu_rcm_function(kin: Kinematics) -> ca.Function:
    return kin.cached_function("mu_rcm_test", lambda: {
        "mu": kin.mu, "mu_rcm": kin.mu_rcm, "logmu_rcm": kin.logmu_rcm,
        "grad": kin.grad_logmu_rcm, "J": kin.J, "Jp": kin.J_rcm["paper"],
        "Jt": kin.J_rcm["tangent"], "tip": kin.tip, "start": kin.shaft_start})


def _on_shaft_states(kin: Kinematics, n: int, seed: int):
    """Random configurations with the trocar on the shaft, 20-80 % of the way to the tip."""
    rng = np.random.default_rng(seed)
    f = _mu_rcm_function(kin)
    for q in random_qs(kin.robot, n, seed=seed, margin=0.2):
        o = f(q=q, r_rcm=np.zeros(3))
        a, b = np.ravel(o["start"]), np.ravel(o["tip"])
        yield q, a + rng.uniform(0.2, 0.8) * (b - a)


def test_mu_rcm_gradient_against_central_differences(kin):
    """grad log mu_rcm by AD equals central differences of log mu_rcm (trocar off the shaft too)."""
    f = _mu_rcm_function(kin)
    rng = np.random.default_rng(21)
    eps = 1e-6
    for i, (q, r) in enumerate(_on_shaft_states(kin, 8, seed=20)):
        if i % 2:  # half the states with the trocar 5 mm off the shaft: the gradient is not
            r = r + 5e-3 * rng.normal(size=3)  # only for the constraint's own manifold
        o = f(q=q, r_rcm=r)
        g = np.ravel(o["grad"])
        fd = np.array([(float(f(q=q + eps * e, r_rcm=r)["logmu_rcm"])
                        - float(f(q=q - eps * e, r_rcm=r)["logmu_rcm"])) / (2 * eps)
                       for e in np.eye(kin.nq)])
        assert float(o["mu_rcm"]) > 1e-4  # a regular state: MU_EPS does not matter here
        assert np.max(np.abs(g - fd)) <= 1e-6 * max(1.0, np.max(np.abs(g)))


def test_mu_rcm_is_the_manipulability_on_the_rcm_null_space(kin):
    """mu_rcm = sqrt(det(J N N^T J^T)) for an orthonormal basis N of null(J_rcm), from the SVD.

    Independent of the closed form: N from numpy's SVD of the tangent form's J_rcm, and of the
    paper form's (rank 2 on the shaft: the same null space); also the Schur-complement
    identity mu_rcm^2 = det(A A^T) / det(J_r J_r^T), A = [J; J_r]. And mu_rcm <= mu (P <= I),
    strictly: the RCM removes motions that move the tip.
    """
    f = _mu_rcm_function(kin)
    for q, r in _on_shaft_states(kin, 10, seed=30):
        o = f(q=q, r_rcm=r)
        J, mu, mu_rcm = np.array(o["J"]), float(o["mu"]), float(o["mu_rcm"])
        for name, rank in (("Jt", 2), ("Jp", 2)):
            Jr = np.array(o[name])
            _, s, Vt = np.linalg.svd(Jr)
            assert int(np.sum(s > 1e-9 * s[0])) == rank
            N = Vt[rank:].T  # (n, n - 2), orthonormal
            assert mu_rcm == pytest.approx(np.sqrt(np.linalg.det(J @ N @ N.T @ J.T)), rel=1e-8)
        Jt = np.array(o["Jt"])
        A = np.vstack([J, Jt])
        ratio = np.linalg.det(A @ A.T) / np.linalg.det(Jt @ Jt.T)
        assert mu_rcm == pytest.approx(np.sqrt(ratio), rel=1e-8)
        assert 0.0 < mu_rcm < mu


def test_mu_rcm_stays_finite_where_the_rcm_constraint_loses_rank(lwr):
    """The stretched LWR4+ (q = 0): joints 2, 4, 6 are parallel, so J_rcm has rank 1 and mu = 0.

    The damped projector keeps mu_rcm, log mu_rcm and its gradient finite there (no NaN
    reaches a tick's QP or a run's summary).
    """
    f = _mu_rcm_function(lwr)
    q = np.zeros(7)
    o = f(q=q, r_rcm=np.zeros(3))
    a, b = np.ravel(o["start"]), np.ravel(o["tip"])
    o = f(q=q, r_rcm=0.5 * (a + b))
    s = np.linalg.svd(np.array(o["Jt"]), compute_uv=False)
    assert s[1] < 1e-9 * s[0]  # the RCM constraint is singular here
    assert float(o["mu"]) < 1e-9 and float(o["mu_rcm"]) < 1e-9
    assert np.isfinite(float(o["logmu_rcm"])) and np.all(np.isfinite(np.ravel(o["grad"])))
