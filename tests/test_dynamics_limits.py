"""--stop-at-limit in the dynamic regime: the plant's true q / q̇ leaving the robot's limits."""

from __future__ import annotations

import json

import numpy as np

from toolkit.apps.cli import main
from toolkit.core.runfile import check_run, load_series
from toolkit.model.metrics import HARD_LIMIT_TOL
from toolkit.problem import load_problem
from toolkit.sim.loop import run


def _first_plant_violation(pr, q: np.ndarray, v: np.ndarray) -> int | None:
    """The first tick k whose resulting plant state (q[k+1], v[k+1]) leaves the limits."""
    bad = (np.any(q[1:] < pr.q_min - HARD_LIMIT_TOL, axis=1)
           | np.any(q[1:] > pr.q_max + HARD_LIMIT_TOL, axis=1)
           | np.any(np.abs(v[1:]) > pr.qd_max + HARD_LIMIT_TOL, axis=1))
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def test_dynamic_stop_at_limit_cuts_the_run_after_the_plant_leaves_its_limits(tmp_path):
    # infeasible_limits: velocity limits x0.05, vprnn ignores them, the plant follows its plan
    # and its true joint speed leaves the limits after about 60 ticks.
    pr = load_problem("infeasible_limits", {"problem.duration": 0.12, "dynamics.regime": "dynamic"})
    full = run(pr, "vprnn", check_feasibility=False)
    assert full.summary["stopped_at_limit"] is False and full.summary["stopped_at_tick"] is None
    k0 = _first_plant_violation(pr, full.series["q"], full.series["qdot"])
    assert k0 is not None and 0 < k0 < pr.n_ticks - 1
    # The command (a reference here) left the limits earlier than the plant did.
    assert np.any(np.abs(full.series["qdot_ref"][:k0]) > pr.qd_max)

    res = run(pr, "vprnn", check_feasibility=False, stop_at_limit=True)
    s, m = res.summary, res.meta
    assert s["stopped_at_limit"] is True and s["ticks"] == k0 + 1 and s["stopped_at_tick"] == k0
    assert m["dynamics"]["stopped"] is True and m["dynamics"]["stop_tick"] == k0
    assert m["dynamics"]["stop_time_s"] == (k0 + 1) * pr.dt
    assert "velocity" in s["stop_reason"] and m["stop_reason"] == s["stop_reason"]
    assert m["dynamics"]["ended_early"] is False  # stopped, not failed
    # Series cut consistently: N + 1 states, N ticks, and the last state is the violating one.
    n = k0 + 1
    ser = res.series
    for key in ("t", "q", "qdot", "q_ref", "incision_force", "tip", "tracking_error", "rcm_error"):
        assert len(ser[key]) == n + 1, key
    for key in ("qdot_ref", "tau", "tau_cmd", "saturated", "q_measured", "status", "tick_us"):
        assert len(ser[key]) == n, key
    assert np.any(np.abs(ser["qdot"][-1]) > pr.qd_max + HARD_LIMIT_TOL)
    assert _first_plant_violation(pr, ser["q"][:-1], ser["qdot"][:-1]) is None
    # Nothing computed before the stop differs from the full run.
    np.testing.assert_array_equal(ser["q"], full.series["q"][:n + 1])
    np.testing.assert_array_equal(ser["tau"], full.series["tau"][:n])
    # The run file keeps the contract.
    path = tmp_path / "stopped.npz"
    res.save(path)
    series, meta, summary = load_series(path)
    check_run(series, meta)
    assert meta["stopped_at_tick"] == k0 and summary["ticks"] == n


def test_dynamic_stop_at_limit_leaves_a_clean_run_alone(capsys):
    assert main(["run", "paper_sinusoid_dynamic", "--duration", "0.05", "--stop-at-limit",
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["regime"] == "dynamic" and s["stopped_at_limit"] is False and s["ticks"] == 50


def test_an_inaccurate_tick_whose_plant_leaves_the_limits_reads_outside_limits():
    # mpc-rti keeps its commands inside the tick box, and its plant, lagging behind the
    # compliance controller, passes qd_max in the start transient (from about 50 ms). Every
    # tick is made `inaccurate` here (as an RTI step or a neural law without its residual
    # reports): the plant's limits are checked whatever the method said, as the box is.
    from toolkit.methods.base import Status
    from toolkit.methods.mpc import MpcRti

    class Inaccurate(MpcRti):
        name = "mpc-rti-inaccurate"

        def _step(self, k, t, q):
            sol = super()._step(k, t, q)
            sol.status = Status.INACCURATE
            return sol

    pr = load_problem("paper_sinusoid_dynamic", {"problem.duration": 0.08})
    res = run(pr, Inaccurate(pr, compile=False), check_feasibility=False)
    q, v, status = res.series["q"], res.series["qdot"], res.series["status"]
    out = (np.any(q[1:] < pr.q_min - HARD_LIMIT_TOL, axis=1)
           | np.any(q[1:] > pr.q_max + HARD_LIMIT_TOL, axis=1)
           | np.any(np.abs(v[1:]) > pr.qd_max + HARD_LIMIT_TOL, axis=1))
    assert 0 < out.sum() < len(out)
    assert set(status[out]) == {"outside_limits"}
    assert set(status[~out]) == {"inaccurate"}
    assert res.summary["status_counts"] == {"inaccurate": int((~out).sum()),
                                            "outside_limits": int(out.sum())}
