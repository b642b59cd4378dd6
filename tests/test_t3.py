"""T3 is served: the manipulability task raises mu (or mu_rcm, when selected), for every method that has it.

For each method with a T3 term, a closed-loop run of ``paper_sinusoid`` with Table I's
weight (h0 = 0.1 for ``vprnn`` and the QP families, the RNN row's h0 = 0.01 for the Jin
networks, the default k0 = 1 for ``nullspace``) must end with a mean manipulability above
the same run with the weight set to 0, by a clear margin. A sign error in the
manipulability term (minimising mu instead) makes the weighted run's mean *lower* and
fails these tests.

Margins. Over 1 s with Table I's QP weight (h0/h1 = 0.01) the measured rise of mean mu is
about 1.4e-5 relative; the runs are deterministic and the tick solvers agree to ~1e-9
relative (``vprnn`` and ``znn`` differ by 3e-9 m^3 on mu), so a required rise of 5e-6
relative (a third of the effect, 5000 times the solver noise) is a clear margin. The
null-space law (k0 = 1) and the RNN weights (h0/h1 = 1) move much more along the null
space (rises 5e-4 and 1.2e-3); they must clear 1e-4.
"""

from __future__ import annotations

from functools import cache

import pytest

from tests.problems import base_problem
from toolkit.sim.loop import run

DURATION = 1.0
#: method -> (how its T3 weight is set, required relative rise of mean mu)
METHODS = {
    "vprnn": ("qp", 5e-6),
    "vprnn-bounded": ("qp", 5e-6),
    "znn": ("qp", 5e-6),
    "proxqp-warm": ("qp", 5e-6),
    "qp-daqp": ("qp", 5e-6),
    "nullspace": ("k0", 1e-4),
    "rnn-jin": ("rnn", 1e-4),
    "rnn-jin-rcm": ("rnn", 1e-4),
}


@cache
def mean_mu(method: str, weighted: bool) -> float:
    """Mean manipulability of a DURATION run of ``method``, T3 weight as Table I or 0."""
    pr = base_problem().with_(duration=DURATION)
    kind = METHODS[method][0]
    opts = {}
    if kind == "qp" and not weighted:
        pr = pr.with_(qp_params=pr.qp_params.replace(h0=0.0))
    elif kind == "rnn" and not weighted:
        pr = pr.with_(rnn_params=pr.rnn_params.replace(h0=0.0))
    elif kind == "k0" and not weighted:
        opts["k0"] = 0.0
    res = run(pr, method, **opts)
    counts = res.summary["status_counts"]
    # Jin's network starts from x = 0 and rnn-jin-rcm's never meets its tasks to ok_tol
    # within a tick: those ticks are honestly ``inaccurate``; nothing else may fail.
    allowed = {"ok", "optimal"} | ({"inaccurate"} if kind == "rnn" else set())
    assert set(counts) <= allowed, f"{method}: ticks with a failing status {counts}"
    return float(res.summary["manipulability_mean"])


def test_table_weights_are_positive():
    """The Table I weights these tests rely on (a zero weight would make them vacuous)."""
    pr = base_problem()
    assert pr.qp_params.h0 > 0 and pr.rnn_params.h0 > 0


@pytest.mark.parametrize("method", list(METHODS))
def test_t3_raises_manipulability(method):
    """Mean mu with the T3 weight exceeds mean mu without it by the method's margin."""
    on, off = mean_mu(method, True), mean_mu(method, False)
    rise = (on - off) / off
    margin = METHODS[method][1]
    assert rise > margin, (f"{method}: mean mu {on:.9g} with T3 vs {off:.9g} without "
                           f"(relative rise {rise:.3g}, required > {margin:g})")


# ---------------------------------------------------------------- t3 = "mu_rcm"
#: method -> required relative rise of mean mu_rcm with t3 = "mu_rcm" over t3 = "mu" (circle,
#: 1 s, Table I's weights). Measured: +5.0e-5 for the QP (h0 = 0.1; +5.0e-3 at h0 = 10) and
#: +6.5e-4 for the null-space law (k0 = 1); the QP solvers agree to ~1e-9 relative.
MU_RCM_METHODS = {"qp-daqp": 1e-5, "nullspace": 1e-4}


@cache
def dexterity(method: str, t3: str) -> tuple[float, float]:
    """(mean mu, mean mu_rcm) of a DURATION run of ``method`` on ``circle`` with T3 = ``t3``."""
    from toolkit.problem import load_problem

    pr = load_problem("circle").with_(duration=DURATION)
    res = run(pr.with_(qp_params=pr.qp_params.replace(t3=t3)), method)
    s = res.summary
    assert set(s["status_counts"]) <= {"ok", "optimal"}, s["status_counts"]
    return float(s["manipulability_mean"]), float(s["manipulability_rcm_mean"])


@pytest.mark.parametrize("method", list(MU_RCM_METHODS))
def test_t3_mu_rcm_raises_mu_rcm(method):
    """Each objective wins its own measure: t3 = "mu_rcm" raises mean mu_rcm, t3 = "mu" mean mu."""
    mu_a, rcm_a = dexterity(method, "mu")
    mu_b, rcm_b = dexterity(method, "mu_rcm")
    rise = (rcm_b - rcm_a) / rcm_a
    assert rise > MU_RCM_METHODS[method], (f"{method}: mean mu_rcm {rcm_b:.9g} (t3 = mu_rcm) vs "
                                           f"{rcm_a:.9g} (t3 = mu), relative rise {rise:.3g}")
    assert mu_a > mu_b
    assert rcm_b < mu_b  # mu_rcm <= mu along the whole run, on average too


def test_t3_key_of_the_problem_file():
    """``[params.qp] t3`` selects the objective; default "mu"; anything else is a one-line error."""
    from toolkit.core.exceptions import ProblemError
    from toolkit.problem import load_problem

    assert load_problem("circle").qp_params.t3 == "mu"
    assert load_problem("circle", {"params.qp.t3": "mu_rcm"}).qp_params.t3 == "mu_rcm"
    assert load_problem("circle", {"params.rnn.t3": "mu_rcm"}).rnn_params.t3 == "mu_rcm"
    with pytest.raises(ProblemError, match="params.qp.t3") as e:
        load_problem("circle", {"params.qp.t3": "logmu"})
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------- the optimum and the NMPC follow t3
def test_stage_objective_mu_rcm_is_the_kinematic_mu_rcm():
    """The NLP stage's ``mu_rcm`` objective is the metric the runs report (an independent path:
    :func:`toolkit.model.metrics.state_metrics` feeds the trocar as an input, the stage bakes it in)."""
    import numpy as np

    from toolkit.model.kinematics import MU_EPS, Kinematics
    from toolkit.model.metrics import state_metrics
    from toolkit.problem import load_problem
    from toolkit.reference.transcription import StageFunctions

    pr = load_problem("circle")
    q = pr.q0 + np.random.default_rng(3).normal(scale=0.2, size=(20, pr.robot.nq))
    met = state_metrics(Kinematics(pr.robot), q, pr.r_rcm, np.zeros((20, 3)))
    lin = StageFunctions(pr, "mu_rcm").phi
    log = StageFunctions(pr, "logmu_rcm").phi
    got = np.array([float(lin(qk)) for qk in q])
    np.testing.assert_allclose(got, met["manipulability_rcm"], rtol=1e-12)
    # log regularised as log mu is (MU_EPS)
    np.testing.assert_allclose([float(log(qk)) for qk in q], 0.5 * np.log(got**2 + MU_EPS**2),
                               rtol=1e-12)
    assert np.all(got < met["manipulability"])  # P_r <= I


def test_objective_follows_the_problems_t3():
    """``reference`` (no --objective) and the NMPC (no objective option) maximise what T3 does."""
    from toolkit.methods.registry import make_method
    from toolkit.problem import load_problem
    from toolkit.reference.transcription import objective_for_t3

    pr = load_problem("circle").with_(duration=0.2)
    rcm = pr.with_(qp_params=pr.qp_params.replace(t3="mu_rcm"))
    assert objective_for_t3(pr) == "mu" and objective_for_t3(rcm, log=True) == "logmu_rcm"
    assert make_method("mpc-rti", rcm, compile=False).nlp.objective == "mu_rcm"
    assert make_method("mpc-rti", pr, compile=False).nlp.objective == "mu"
    assert make_method("mpc-rti", rcm, compile=False, objective="logmu").nlp.objective == "logmu"


def test_each_offline_optimum_wins_its_own_measure():
    """The trajectory optimum with objective mu_rcm has the larger mean mu_rcm, the one with mu
    the larger mean mu (both feasible to the NLP's tolerance): a wrong sign or a stage that
    ignored the objective fails one of the two."""
    import numpy as np

    from toolkit.model.kinematics import Kinematics
    from toolkit.model.metrics import state_metrics
    from toolkit.problem import load_problem
    from toolkit.reference.trajectory import TrajectoryNLP

    pr = load_problem("circle").with_(duration=0.3)
    a, b = (TrajectoryNLP(pr, 0.01, obj, compile=False).solve() for obj in ("mu", "mu_rcm"))
    assert a.success and b.success, (a.status, b.status)
    assert b.objective == "mu_rcm"
    kin, z = Kinematics(pr.robot), np.zeros((len(a.t) - 1, 3))
    ma, mb = (state_metrics(kin, r.q[1:], pr.r_rcm, z) for r in (a, b))
    assert mb["manipulability_rcm"].mean() > ma["manipulability_rcm"].mean()
    assert ma["manipulability"].mean() > mb["manipulability"].mean()
