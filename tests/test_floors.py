"""The discretisation floors of the kinematic loop: derivation checked against runs."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.analysis.floors import (
    ZohErrorFloors,
    discretisation_error_floor,
    reference_error_floors,
    zoh_error_floors,
)
from toolkit.analysis.gaps import gap_feasibility
from toolkit.problem import load_problem
from toolkit.sim.loop import run


@pytest.mark.parametrize("name", ["paper_sinusoid", "circle"])
def test_zoh_floor_predicts_the_measured_errors(name):
    """An exact method's errors after 1 s are 75-105 % of its motion's zero-order-hold floors.

    The floors come from the in-tick accelerations by AD alone; the errors from the
    simulated loop. The first-order error dynamics (rate k) lag and smooth the forcing, so
    the largest error sits a little below the largest floor. A wrong
    derivation (e.g. the path's acceleration alone) misses the circle's tracking error by a
    factor of about 3.6.
    """
    p = load_problem(name).with_(duration=3.0)
    r = run(p, "vprnn", check_feasibility=False)
    s = r.series
    n = len(s["qdot"])
    f = zoh_error_floors(p, s["t"][:n], s["q"][:n], s["qdot"])
    trk = r.summary["tracking_error_max_after_1s_m"]
    rcm = r.summary["rcm_error_max_after_1s_m"]
    assert 0.75 * f.tracking <= trk <= 1.05 * f.tracking
    assert 0.75 * f.rcm <= rcm <= 1.05 * f.rcm
    if name == "circle":
        assert trk > 2.5 * discretisation_error_floor(p)  # the path-only formula is not the floor


def test_zoh_floor_of_a_motionless_hold_is_zero():
    p = load_problem("paper_sinusoid").with_(duration=1.0)
    t = np.linspace(1.0, 1.2, 5)
    q = np.tile(np.array(p.q0, dtype=float), (5, 1))
    f = zoh_error_floors(p, t, q, np.zeros_like(q))
    # the target still accelerates (sinusoid), the RCM point does not move
    assert f.rcm == 0.0
    assert f.tracking > 0.0


def test_reference_floors_use_interval_velocities():
    p = load_problem("paper_sinusoid").with_(duration=2.0)
    t = np.array([1.0, 1.01, 1.02])
    q0 = np.array(p.q0, dtype=float)
    q = np.stack([q0, q0 + 0.01, q0 + 0.03])
    got = reference_error_floors(p, {"t": t, "q": q}, after=1.0)
    mid = 0.5 * (q[1:] + q[:-1])
    u = np.diff(q, axis=0) / 0.01
    want = zoh_error_floors(p, np.array([1.005, 1.015]), mid, u, after=1.0)
    assert got.tracking == pytest.approx(want.tracking, rel=1e-12)
    assert got.rcm == pytest.approx(want.rcm, rel=1e-12)


def test_gap_feasibility_per_task_floors():
    f = ZohErrorFloors(tracking=1e-5, rcm=2e-6)
    ok = gap_feasibility(2.9e-5, 5.9e-6, f)
    assert ok["feasible"] and ok["violation_floors"] == pytest.approx(2.95)
    bad = gap_feasibility(1e-5, 7e-6, f)  # RCM at 3.5 of its own floor
    assert not bad["feasible"] and bad["violation_floors"] == pytest.approx(3.5)
    assert gap_feasibility(None, 1e-6, f)["feasible"] is False
    one = gap_feasibility(2e-5, 2e-5, 1e-5)  # one number for both tasks
    assert one["feasible"] and one["violation_floors"] == pytest.approx(2.0)
