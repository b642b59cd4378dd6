"""The scenarios study and its shipped problems: each problem does what its name says.

limit_position: a box-aware method's command sits on the position bound on some ticks while
the box-unaware VPRNN leaves the limit; limit_velocity: the velocity box binds on part of
the run and most ticks stay feasible; singular_passage: sigma_min(J_T) falls below a
threshold on the passage and rises again; little_redundancy: a one-dimensional null space
of the tasks that mu depends on. Plus the study's rows, its seeded families and a --quick run.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from studies import scenarios as sc
from toolkit.analysis.verdicts import VERDICTS
from toolkit.model.kinematics import Kinematics
from toolkit.problem import load_problem
from toolkit.sim.loop import run


def _statuses(series) -> dict[str, int]:  # noqa: ANN001 - series mapping
    st, c = np.unique(np.asarray(series["status"]), return_counts=True)
    return {str(a): int(b) for a, b in zip(st, c)}


def test_limit_position_binds_for_the_qp_and_is_left_by_vprnn():
    pr = load_problem("limit_position").with_(duration=2.5)
    j, lo = 4, float(pr.q_min[4])
    assert lo == pytest.approx(-0.25)
    qp = run(pr, "proxqp-warm", check_feasibility=False)
    q, qd = np.asarray(qp.series["q"]), np.asarray(qp.series["qdot"])
    bound = pr.alpha * (lo - q[: len(qd), j])
    on_bound = np.abs(qd[:, j] - bound) < 1e-6
    assert on_bound.sum() > 100  # the command sits on alpha (q_min - q) for > 0.1 s
    assert q[:, j].min() >= lo - 1e-6
    assert qp.summary["joint_limit_violation_max_rad"] <= 1e-6
    assert qp.summary["tracking_error_max_after_1s_m"] < 2e-5  # the tasks still hold
    free = run(pr, "vprnn", check_feasibility=False)
    assert np.asarray(free.series["q"])[:, j].min() < lo - 0.05
    assert free.summary["joint_limit_violation_max_rad"] > 0.05
    assert _statuses(free.series).get("outside_limits", 0) > 100


def test_limit_velocity_saturates_on_part_of_the_run_only():
    pr = load_problem("limit_velocity").with_(duration=0.8)
    vmax = np.asarray(pr.qd_max)
    qp = run(pr, "proxqp-warm", check_feasibility=False)
    qd = np.abs(np.asarray(qp.series["qdot"]))
    active = (qd > vmax * (1 - 1e-6)).any(axis=1)
    assert 0.05 < active.mean() < 0.8  # binds on part of the run, not all of it
    st = _statuses(qp.series)
    assert st.get("optimal", 0) > 0.5 * len(qd)  # mostly feasible
    free = run(pr, "vprnn", check_feasibility=False)
    assert free.summary["velocity_limit_violation_max_rad_s"] > 1e-3  # the path needs more
    # with the robot's own limits nothing binds
    relaxed = run(load_problem("limit_velocity", {"limits.velocity_scale": 1.0}).with_(duration=0.8),
                  "vprnn", check_feasibility=False)
    assert np.max(np.abs(np.asarray(relaxed.series["qdot"])) / np.asarray(
        load_problem("limit_velocity", {"limits.velocity_scale": 1.0}).qd_max)) < 0.5


def test_singular_passage_passes_close_to_the_singularity_and_leaves():
    pr = load_problem("singular_passage")
    res = run(pr, "vprnn", check_feasibility=False)
    kin = Kinematics(pr.robot)
    q = np.asarray(res.series["q"])[::50]
    smin = np.array([np.linalg.svd(kin.evaluate(x, pr.r_rcm)["J"], compute_uv=False)[-1] for x in q])
    assert smin[0] > 0.06 and smin[-1] > 0.06  # starts and ends away from it
    assert smin.min() < 0.02  # the passage
    k = int(np.argmin(smin))
    assert 2.0 < 0.05 * k < 3.0  # around t = 2.5 s
    assert res.summary["tracking_error_max_m"] < 1e-4


def test_little_redundancy_leaves_one_direction_that_mu_depends_on():
    pr = load_problem("little_redundancy")
    assert pr.robot.nq == 6
    kin = Kinematics(pr.robot)
    o = kin.evaluate(pr.q0, pr.r_rcm)
    A = np.vstack([o["J"], o["J_rcm"]])
    s = np.linalg.svd(A, compute_uv=False)
    assert A.shape == (5, 6) and s[-1] > 1e-3  # full row rank: null space of dimension 1
    n = np.linalg.svd(A)[2][-1]
    assert abs(float(o["grad_logmu"] @ n)) > 1e-3  # mu changes along it: a real choice
    # with a straight tool the one direction is the roll about the shaft, which mu ignores
    straight = load_problem("little_redundancy", {"robot.tool_axis": [0.0, 0.0, 1.0]})
    o2 = Kinematics(straight.robot).evaluate(straight.q0, straight.r_rcm)
    n2 = np.linalg.svd(np.vstack([o2["J"], o2["J_rcm"]]))[2][-1]
    assert abs(float(o2["grad_logmu"] @ n2)) < 1e-9
    assert abs(n2[-1]) > 0.999  # joint 7 alone


def test_study_rows_cover_scenarios_methods_regimes_t3_and_horizons(tmp_path: Path):
    tl = sc.tasks(False, tmp_path)
    params = dict(tl)
    assert len(params) == len(tl)
    runs = [p for p in params.values() if p["task"] == "run"]
    for prob in [*sc.SCENARIOS, sc.CONTROL]:
        for m in sc.METHODS:
            mine = [p for p in runs if p["problem"] == prob and p["method"] == m
                    and p.get("options", {}).get("N") in (None, sc.MPC_OPTIONS["N"])]
            assert {p.get("regime", "kinematic") for p in mine} >= {"kinematic", "dynamic"}
        for m in sc.T3_METHODS:
            assert any(p["problem"] == prob and p["method"] == m
                       and p.get("overrides", {}).get("params.qp.t3") == "mu_rcm" for p in runs)
    dyn = [p for p in runs if p.get("regime") == "dynamic"]
    assert dyn and all(p["dynamics"]["disturbances"]["incision_stiffness"] == 1000.0 for p in dyn)
    for prob in sc.SCENARIOS:
        assert f"{prob}__reference" in params
        for mode in sc.MODES:
            for N in sc.HORIZONS:
                key = f"{prob}__{mode}__N{N}__horizon"
                assert (key in params) == ((prob, mode, N) not in sc.HORIZON_SKIP)
                if key in params:
                    assert params[key]["options"]["N"] == N
    assert set(sc.HORIZONS) >= {1, 5, 10, 50}
    # nullspace's k0 follows the T3 objective (mu_rcm is two orders of magnitude below mu)
    k_mu = sc.method_params("limit_position", "nullspace")["options"]["k0"]
    k_rcm = sc.method_params("limit_position", "nullspace", "mu_rcm")["options"]["k0"]
    assert k_rcm > 30 * k_mu


def test_family_samples_are_seeded_reachable_and_varied():
    assert sc.FAMILY_SAMPLES >= 50
    a, rej_a = sc.family_samples("random_paths", 6, 3.0)
    b, rej_b = sc.family_samples("random_paths", 6, 3.0)
    assert a == b and rej_a == rej_b
    amps = np.array([s["toml_changes"]["trajectory"]["amplitude"] for s in a])
    assert np.ptp(amps, axis=0).min() > 0.005  # the draws differ
    seeds = {s["toml_changes"]["perturbation"]["seed"] for s in a}
    assert len(seeds) == len(a)
    from toolkit.problem import problem_from_dict

    base = load_problem("limit_position")
    for s in sc.family_samples("random_paths_limited", 3, 3.0)[0]:
        pr = problem_from_dict(sc._merge(base.source, s["toml_changes"]), path=base.path)
        assert pr.q_min[4] == pytest.approx(-0.25) and s["floor"] > 0


@pytest.mark.slow
def test_quick_study_writes_a_report_with_verdicts_in_the_vocabulary(tmp_path: Path):
    out = tmp_path / "scen"
    assert sc.main(["--quick", "--out", str(out), "--jobs", "1"]) == 0
    assert (out / "REPORT.md").is_file()
    with open(out / "claims.csv") as f:
        claims = list(csv.DictReader(f))
    assert len(claims) >= 4
    for c in claims:
        assert c["verdict"] in VERDICTS
        assert (c["condition"] != "") == (c["verdict"] == "conditional")
    with open(out / "scenarios.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["regime"] for r in rows} == {"kinematic", "dynamic"}
    assert {r["t3"] for r in rows if r["method"] == "proxqp-warm"} == {"mu", "mu_rcm"}
    assert all(r["success"] in ("True", "False") for r in rows)
    with open(out / "families.csv") as f:
        fam = list(csv.DictReader(f))
    assert {r["method"] for r in fam} == {"vprnn", "proxqp-warm"}
    assert all(0.0 <= float(r["success_rate"]) <= 1.0 for r in fam)
