"""Per-tick metrics of a run, recomputed from q(t) with the kinematics, and the run summary.

Every error figure is computed from the quantity it names: the tracking error is
``|f1(q_k) - X_d(t_k)|`` and the RCM error the distance from the trocar point to the shaft
line at q_k, both from the stored q, never from a method's internal estimate.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toolkit.model.kinematics import Kinematics


def state_metrics(kin: Kinematics, q: np.ndarray, r_rcm: np.ndarray,
                  tip_des: np.ndarray) -> dict[str, np.ndarray]:
    """Tip, tracking error, RCM distance, manipulability mu and mu_rcm at each row of ``q`` (K, 7).

    ``manipulability_rcm`` is :attr:`toolkit.model.kinematics.Kinematics.mu_rcm`, the
    manipulability left under the RCM constraint at the trocar ``r_rcm``.

    All K states in a few calls of one compiled, mapped CasADi Function
    (:func:`toolkit.core.cache.map_eval`).
    """
    from toolkit.core.cache import map_eval

    K = q.shape[0]
    f = kin.cached_function("metrics", lambda: {"tip": kin.tip,
                                                 "shaft_distance": kin.shaft_distance,
                                                 "mu": kin.mu, "mu_rcm": kin.mu_rcm})
    r = np.tile(np.asarray(r_rcm, dtype=float).reshape(3, 1), (1, K))
    tip_m, dist, mu_m, mu_rcm = map_eval(f, [np.asarray(q, dtype=float).T, r])
    tip = tip_m.T
    err = np.linalg.norm(tip - tip_des, axis=1)
    return {"tip": tip, "tracking_error": err, "rcm_error": dist.ravel(),
            "manipulability": mu_m.ravel(), "manipulability_rcm": mu_rcm.ravel()}


def limit_margins(q: np.ndarray, qdot: np.ndarray, q_min: np.ndarray, q_max: np.ndarray,
                  qd_max: np.ndarray) -> dict[str, np.ndarray]:
    """Margins to the position and velocity limits.

    Returns the smallest distance to a position limit per state [rad] (< 0: violated) and
    the smallest velocity margin ``qd_max - |q_dot|`` per tick [rad/s] (< 0: violated).
    """
    pos = np.minimum(q - q_min, q_max - q).min(axis=1)
    vel = (qd_max - np.abs(qdot)).min(axis=1) if len(qdot) else np.zeros(0)
    return {"position_margin": pos, "velocity_margin": vel}


#: [rad, rad/s] The one hard-limit tolerance. A state or joint velocity beyond the robot's
#: hard limits (q_min/q_max, qd_max) by more than this has left them: the stop rule
#: (:func:`toolkit.sim.plant.limit_stop`, both regimes), the dynamic regime's ``outside_limits``
#: on the plant state, :func:`first_limit_violation`, and the command-box check of every tick
#: (``toolkit.methods.base.LIMIT_TOL`` is this constant). Why 1e-6: a command the solver puts
#: on an active bound must not count as leaving it, and solvers stop at a tolerance
#: (high-accuracy QPs stay within 1e-8 of the box), while 1e-6 rad (about 6e-5 degrees) is
#: far below any limit margin that matters physically. The
#: plant-state check of the dynamic regime used 1e-9 before; one value keeps a state that one
#: rule accepts from being refused by another.
HARD_LIMIT_TOL = 1e-6


def first_limit_violation(t: np.ndarray, position_margin: np.ndarray,
                          velocity_margin: np.ndarray, tol: float = HARD_LIMIT_TOL) -> float | None:
    """Time [s] of the first state beyond q_min/q_max or command beyond qd_max (None: never).

    ``position_margin`` has one entry per state (time ``t[k]``), ``velocity_margin`` one per
    tick (the command sent at ``t[k]``).
    """
    pos = np.flatnonzero(np.asarray(position_margin) < -tol)
    vel = np.flatnonzero(np.asarray(velocity_margin) < -tol)
    firsts = [int(a[0]) for a in (pos, vel) if a.size]
    return float(t[min(firsts)]) if firsts else None


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def summarize(series: dict[str, Any], problem_name: str, method: str, dt: float,
              setup_s: float | None = None, deadline_us: float | None = None) -> dict[str, Any]:
    """The run summary of DESIGN §5 from a run's time series (a dict of arrays).

    ``first_limit_violation_s`` is the time of the first state beyond the robot's position
    limits or command beyond its velocity limits (:func:`first_limit_violation`; None when
    the run never leaves them): where the real robot would have stopped.
    ``setup_s`` is the method's one-off set-up before t = 0 (``Method.prepare`` and
    ``reset``, timed by the simulator); ``deadline_misses`` counts ticks slower than
    ``deadline_us`` (default: dt).
    """
    t = series["t"]
    err = series["tracking_error"]
    rcm = series["rcm_error"]
    mu = series["manipulability"]
    status = [str(s) for s in series["status"]]
    kkt = np.asarray(series["kkt_residual"], dtype=float)
    tick_us = np.asarray(series["tick_us"], dtype=float)
    after = t >= 1.0
    counts: dict[str, int] = {}
    for s in status:
        counts[s] = counts.get(s, 0) + 1
    kkt_f = kkt[np.isfinite(kkt)]
    return {
        "problem": problem_name,
        "method": method,
        "ticks": int(len(status)),
        "dt": dt,
        "tracking_error_max_m": float(np.max(err)),
        "tracking_error_rms_m": _rms(err),
        "tracking_error_max_after_1s_m": float(np.max(err[after])) if after.any() else None,
        "rcm_error_max_m": float(np.max(rcm)),
        "rcm_error_rms_m": _rms(rcm),
        "rcm_error_max_after_1s_m": float(np.max(rcm[after])) if after.any() else None,
        "manipulability_mean": float(np.mean(mu)),
        "manipulability_min": float(np.min(mu)),
        "manipulability_rcm_mean": float(np.mean(series["manipulability_rcm"]))
        if "manipulability_rcm" in series else None,
        "manipulability_rcm_min": float(np.min(series["manipulability_rcm"]))
        if "manipulability_rcm" in series else None,
        "joint_limit_violation_max_rad": float(max(0.0, -np.min(series["position_margin"]))),
        "velocity_limit_violation_max_rad_s": float(max(0.0, -np.min(series["velocity_margin"])))
        if len(series["velocity_margin"]) else 0.0,
        "first_limit_violation_s": first_limit_violation(t, series["position_margin"],
                                                         series["velocity_margin"]),
        "kkt_residual_max": float(np.max(kkt_f)) if kkt_f.size else None,
        "tick_us_median": float(np.median(tick_us)) if tick_us.size else None,
        "tick_us_p99": float(np.percentile(tick_us, 99)) if tick_us.size else None,
        "tick_us_p999": float(np.percentile(tick_us, 99.9)) if tick_us.size else None,
        "tick_us_max": float(np.max(tick_us)) if tick_us.size else None,
        "setup_s": None if setup_s is None else float(setup_s),
        "deadline_us": float(dt * 1e6 if deadline_us is None else deadline_us),
        "deadline_misses": int(np.sum(tick_us > (dt * 1e6 if deadline_us is None
                                                 else deadline_us))),
        "status_counts": counts,
        "infeasible_ticks": int(np.sum(~np.asarray(series["tick_feasible"], dtype=bool)))
        if "tick_feasible" in series else None,
        "fallback_ticks": int(np.sum(series["fallback_used"])) if "fallback_used" in series else 0,
        "near_singular_states": int(np.sum(series["near_singular"])) if "near_singular" in series else None,
        "jjt_cond_max": float(np.max(series["jjt_cond"])) if "jjt_cond" in series else None,
    }
