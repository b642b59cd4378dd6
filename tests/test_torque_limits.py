"""Torque methods against the joint limits, checked on the plant, not on the method's own account.

The check is independent of the methods' bounds: the plant's recorded state (joint angles at
every tick, joint velocity at the end of every tick, from the rigid-body integration) is held
to the problem's position and velocity limits with the one hard-limit tolerance, and a tick
whose state left them must not carry ``ok``/``optimal``.

* ``limit_velocity`` (every velocity limit x 0.22) binds from about 0.07 s to 0.65 s (the
  start's transient): 0.7 s covers it;
* ``limit_position`` (q5 >= -0.25) binds from about 1.9 s on; along the same path q5 first
  rises from -0.20 rad to about -0.17 rad (0.75 s), so the default test puts an upper limit
  q5 <= -0.19 rad, which binds within 0.1 s and over the 0.6 s run; the shipped problem over
  its 5 s is a slow test.
"""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.model.metrics import HARD_LIMIT_TOL
from toolkit.problem import load_problem
from toolkit.sim.loop import run

SUCCESS = {"ok", "optimal"}
LOWERED_Q5_MAX = "[2.96705973, 2.0943951, 2.96705973, 2.0943951, -0.19, 2.0943951, 2.96705973]"


def _dynamic(name: str, duration: float | None = None, **sets: str):
    over = {"dynamics.regime": "dynamic", **sets}
    if duration is not None:
        over["problem.duration"] = duration
    return load_problem(name, [f"{k}={v}" for k, v in over.items()])


def _excess(problem, res):
    """Per tick: how far the plant's end-of-tick velocity and state leave the limits (<= 0: inside)."""
    s = res.series
    v = np.asarray(s["qdot"])[1:]
    q = np.asarray(s["q"])[1:]
    vel = np.max(np.abs(v) - problem.qd_max, axis=1)
    pos = np.max(np.maximum(problem.q_min - q, q - problem.q_max), axis=1)
    return vel, pos, np.asarray(s["status"]).astype(str)


def _check(problem, method):
    res = run(problem, method)
    assert res.summary["regime"] == "dynamic" and not res.summary["ended_early"]
    vel, pos, status = _excess(problem, res)
    out = (vel > HARD_LIMIT_TOL) | (pos > HARD_LIMIT_TOL)
    bad = [(k, status[k], vel[k], pos[k]) for k in np.nonzero(out)[0] if status[k] in SUCCESS]
    assert not bad, f"{len(bad)} ticks left the limits and were called {bad[0][1]}: {bad[:3]}"
    return res, vel, pos, status


@pytest.mark.parametrize("method", ["tsid-qp", "hqp"])
def test_velocity_limits_held_on_the_plant(method):
    """The velocity limits bind (the arm runs on them) and the plant stays within them."""
    pr = _dynamic("limit_velocity", 0.7)
    _, vel, pos, status = _check(pr, method)
    assert np.sum(vel > -1e-3) > 50  # the limits bind: not a vacuous check
    assert np.max(vel) <= HARD_LIMIT_TOL, np.max(vel)
    assert np.max(pos) <= HARD_LIMIT_TOL
    assert np.mean(np.isin(status, list(SUCCESS))) > 0.99


@pytest.mark.parametrize("method", ["tsid-qp", "hqp"])
def test_position_limit_held_on_the_plant(method):
    """An upper limit on q5 binds within the run and the plant's q5 stays below it."""
    pr = _dynamic("limit_position", 0.6, **{"limits.q_max": LOWERED_Q5_MAX})
    _, vel, pos, status = _check(pr, method)
    assert np.sum(pos > -1e-4) > 100  # on the limit for a good part of the run
    assert np.max(pos) <= HARD_LIMIT_TOL, np.max(pos)
    assert np.mean(np.isin(status, list(SUCCESS))) > 0.99


@pytest.mark.slow
@pytest.mark.parametrize("problem", ["limit_velocity", "limit_position"])
@pytest.mark.parametrize("method", ["tsid-qp", "hqp"])
def test_shipped_limit_scenarios_held_on_the_plant(method, problem):
    """The shipped 5 s scenarios: within the limits to the hard-limit tolerance."""
    pr = _dynamic(problem)
    _, vel, pos, _ = _check(pr, method)
    assert max(np.max(vel), np.max(pos)) <= HARD_LIMIT_TOL


def test_no_tick_that_left_the_velocity_limits_is_optimal():
    """Whatever the method's QP certified, a tick whose plant velocity ended beyond the limit
    is not ``optimal``: the statuses of a run are held to the recorded plant state."""
    pr = _dynamic("limit_velocity", 0.7)
    _check(pr, "tsid-qp")


def test_the_unmodelled_incision_is_estimated_and_what_is_left_is_flagged():
    """The incision spring (1000 N/m) is not in the method's model: the tick model's error is
    measured at the next tick and added to its drift. Without that estimate the plant left the
    velocity limit by up to 2.4e-4 rad/s on 593 of these 700 ticks; with it the excess that
    remains (a one-tick-old estimate of a force that changes) stays within 10x the hard-limit
    tolerance, and the ticks that carry it are flagged."""
    pr = _dynamic("limit_velocity", 0.7, **{"dynamics.disturbances.incision_stiffness": 1000.0})
    _, vel, _, status = _check(pr, "tsid-qp")
    assert np.sum(vel > -1e-3) > 50  # the limits bind
    assert np.max(vel) <= 10 * HARD_LIMIT_TOL, np.max(vel)
    assert np.sum(vel > HARD_LIMIT_TOL) < 0.2 * len(vel)


def test_the_tick_model_follows_the_plants_integrator():
    """With the plant integrated by RK4 (the tick model takes the problem's integrator), the
    velocity limits hold as with semi-implicit Euler."""
    pr = _dynamic("limit_velocity", 0.7, **{"dynamics.integrator": '"rk4"'})
    _, vel, _, _ = _check(pr, "tsid-qp")
    assert np.sum(vel > -1e-3) > 50
    assert np.max(vel) <= HARD_LIMIT_TOL, np.max(vel)
