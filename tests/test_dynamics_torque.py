"""Torque commands in the closed loop: a torque method drives the plant directly.

A test-only torque method (gravity compensation of the plant's own model + a joint PD holding
q0) runs on ``paper_sinusoid_dynamic``; the run file says which kind of command it was, stores
the torques as ``tau_cmd`` / ``tau``, and re-integrates independently to the stored q. The
kinematic regime refuses such a method with one line (exit code 2 on the command line).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from test_dynamics_regime import reintegration_error

from toolkit.apps.cli import main
from toolkit.core.exceptions import ProblemError
from toolkit.core.runfile import load_series
from toolkit.methods.base import CommandKind, Method, Status, TickSolution
from toolkit.methods.registry import REGISTRY, register_method
from toolkit.model.rigid_body import build_dynamics_model
from toolkit.problem import load_problem
from toolkit.sim.loop import run

KP, KD = 200.0, 20.0  # [N m/rad], [N m s/rad]: a stiff joint PD, well inside the effort limits


class GravityPD(Method):
    """tau = g(q) + KP (q0 - q) - KD qdot, g of the plant's nominal model (chain + tool)."""

    name = "gravity-pd"
    command = CommandKind.TORQUE

    def __init__(self, problem, **options):
        super().__init__(problem, **options)
        dyn = build_dynamics_model(problem.robot, tool_mass=problem.dynamics.tool_mass,
                                   armature=tuple(problem.dynamics.armature))
        self.dyn = dyn
        self.model = pin.Model(dyn.model)
        self.data = self.model.createData()
        self.q0 = np.asarray(problem.q0, dtype=float).copy()
        self.calls = 0

    def _step(self, k, t, q, qdot):
        self.calls += 1
        g = pin.computeGeneralizedGravity(self.model, self.data, self.dyn.configuration(q))
        return TickSolution(x=g + KP * (self.q0 - q) - KD * qdot, status=Status.OK)


@pytest.fixture(scope="module")
def torque_run(tmp_path_factory):
    pr = load_problem("paper_sinusoid_dynamic", {"problem.duration": 0.3})
    m = GravityPD(pr)
    res = run(pr, m, check_feasibility=False)
    path = tmp_path_factory.mktemp("torque") / "run.npz"
    res.save(path)
    return pr, m, res, path


def test_a_torque_method_drives_the_plant(torque_run):
    pr, m, res, path = torque_run
    series, meta, summary = load_series(path)
    N = pr.n_ticks
    assert m.calls == N  # one call per tick (prepare's dry tick is off: dry_tick False)
    assert meta["command_kind"] == "torque" and meta["regime"] == "dynamic"
    assert "q_ref" not in series and "qdot_ref" not in series  # a torque method has no joint plan
    assert series["tau_cmd"].shape == (N, 7) and series["tau"].shape == (N, 7)
    # the recorded command is the method's torque at the state it saw (no noise: the true state)
    q, v = series["q"], series["qdot"]
    dyn = build_dynamics_model(pr.robot, tool_mass=pr.dynamics.tool_mass)
    model = pin.Model(dyn.model)
    data = model.createData()
    for k in (0, 1, N // 2, N - 1):
        tau = (pin.computeGeneralizedGravity(model, data, dyn.configuration(q[k]))
               + KP * (pr.q0 - q[k]) - KD * v[k])
        np.testing.assert_allclose(series["tau_cmd"][k], tau, atol=1e-9)
    np.testing.assert_array_equal(series["tau"], series["tau_cmd"])  # nothing saturated
    assert not series["saturated"].any()
    # the arm holds q0 against gravity, the incision spring and the start
    assert np.abs(q - pr.q0).max() < 0.01
    assert set(series["status"]) == {"ok"}
    assert summary["tau_abs_max_nm"] < 100


def test_a_torque_run_reintegrates_from_its_run_file(torque_run):
    *_, path = torque_run
    assert reintegration_error(path) < 1e-9


def test_the_kinematic_regime_refuses_a_torque_method(capsys):
    pr = load_problem("paper_sinusoid", {"problem.duration": 0.01})
    with pytest.raises(ProblemError, match="commands joint torques") as e:
        run(pr, GravityPD(pr))
    assert "\n" not in str(e.value)
    register_method("gravity-pd", GravityPD, replace=True)
    try:
        assert main(["run", "paper_sinusoid", "--method", "gravity-pd",
                     "--set", "problem.duration=0.01"]) == 2
    finally:
        REGISTRY.unregister("gravity-pd")
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "torques" in err
