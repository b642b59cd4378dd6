"""A tool that rolls about its own shaft on ticks whose tasks the box cannot meet.

The arm below (six joints) ends with a joint whose axis is the tool's: rolling it moves
neither the tip nor the shaft line, and the tangent RCM rows see it only through the
rotation of their axes (|E_rcm| per radian). A path faster than the velocity limits makes
ticks infeasible; there a command that follows the sign of a rounding-level term swings
that joint between +qd_max and -qd_max tick after tick.
"""

from __future__ import annotations

import numpy as np
import pytest

ARM = """<?xml version="1.0"?>
<robot name="roll6">
  <link name="base"/>
  <joint name="j1" type="revolute"><origin xyz="0 0 0.10"/><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit lower="-2.6" upper="2.6" velocity="3.14" effort="30"/></joint>
  <link name="l1"/>
  <joint name="j2" type="revolute"><origin xyz="0 0 0.05"/><parent link="l1"/><child link="l2"/>
    <axis xyz="0 1 0"/><limit lower="0.0" upper="2.9" velocity="3.14" effort="30"/></joint>
  <link name="l2"/>
  <joint name="j3" type="revolute"><origin xyz="-0.35 0 0"/><parent link="l2"/><child link="l3"/>
    <axis xyz="0 1 0"/><limit lower="-2.8" upper="0.0" velocity="3.14" effort="30"/></joint>
  <link name="l3"/>
  <joint name="j4" type="revolute"><origin xyz="0.22 0 0.06"/><parent link="l3"/><child link="l4"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" velocity="3.14" effort="30"/></joint>
  <link name="l4"/>
  <joint name="j5" type="revolute"><origin xyz="0.07 0 0"/><parent link="l4"/><child link="l5"/>
    <axis xyz="0 0 1"/><limit lower="-1.3" upper="1.3" velocity="3.14" effort="30"/></joint>
  <link name="l5"/>
  <joint name="j6" type="revolute"><origin xyz="0.05 0 0"/><parent link="l5"/><child link="l6"/>
    <axis xyz="1 0 0"/><limit lower="-2.8" upper="2.8" velocity="3.14" effort="30"/></joint>
  <link name="l6"/>
</robot>
"""

PROBLEM = """[problem]
name = "roll6"
duration = {duration}
dt = 0.001
[robot]
urdf = "arm.urdf"
flange_frame = "l6"
tool_length = 0.30
tool_axis = [1.0, 0.0, 0.0]
[start]
q0 = [0.3, 1.2, -1.0, -0.2, 0.3, 0.1]
[trocar]
distance_from_tip = 0.10
[trajectory]
kind = "sinusoid"
amplitude = [0.05, 0.05, 0.0]
period = [0.5, 0.5, 0.5]
[limits]
alpha = 10.0
[params.qp]
preset = "vprnn"
[method]
rcm_form = "tangent"
"""


def _problem(tmp_path, duration):
    from toolkit.problem import load_problem

    (tmp_path / "arm.urdf").write_text(ARM)
    (tmp_path / "p.toml").write_text(PROBLEM.format(duration=duration))
    return load_problem(str(tmp_path / "p.toml"))


def _flips(v):
    return int(np.sum(np.diff(np.sign(v)) != 0))


@pytest.mark.parametrize("name, options", [("vprnn-bounded", {}), ("daqp-direct", {}),
                                           ("mpc-rti", {"compile": False})])
def test_tool_roll_does_not_chatter_on_infeasible_ticks(tmp_path, name, options):
    from toolkit.sim.loop import run

    res = run(_problem(tmp_path, 0.4), name, **options)
    st, roll = res.series["status"], res.series["qdot"][:, -1]
    bad = ~res.series["tick_feasible"]
    assert bad.sum() > 100, res.summary["status_counts"]  # the attack: infeasible stretches
    assert not np.isin(st[bad], ["ok", "optimal"]).any()
    # before: 67 sign changes of the roll in 400 ticks (vprnn-bounded: +-3.14 rad/s every
    # tick), mpc-rti's step iterates; the path's two infeasible stretches need a few.
    assert _flips(roll) <= 8, _flips(roll)
    assert np.abs(np.diff(roll)).max() < 3.0  # never +qd_max to -qd_max in one tick
    kkt = res.series["kkt_residual"][bad]  # none at multipliers that belong to nothing
    assert np.all(kkt[np.isfinite(kkt)] < 1.0)  # (mpc-rti: 1e8 to 1e21 before)
