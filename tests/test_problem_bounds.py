"""Physical bounds of a problem and ``--set``-style overrides, validated like the file."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from toolkit import problem as problem_mod
from toolkit.core.exceptions import ProblemError, RcmkitError
from toolkit.problem import apply_overrides, checks, load_problem, parse_override, problem_from_dict

BASE = load_problem("paper_sinusoid").source


def _with(key: str, value) -> dict:
    return apply_overrides(BASE, {key: value})


@pytest.mark.parametrize(("key", "value", "field"), [
    ("robot.tool_length", 1.0e6, "robot.tool_length"),
    ("problem.dt", 1.0e-9, "problem.dt"),
    ("problem.dt", 0.5, "problem.dt"),
    ("trajectory.period", [1.0e-9, 5.0, 5.0], "trajectory.period"),
    ("limits.velocity_scale", 1.0e6, "limits.velocity_scale"),
    ("limits.qd_max", [1e3] * 7, "limits.qd_max"),
    ("params.qp.h1", 0.0, "params.qp.h1"),
    ("perturbation.seed", -1, "perturbation.seed"),
    ("perturbation.seed", 2**64, "perturbation.seed"),
    ("problem.duration", 10**400, "problem.duration"),
])
def test_physical_bounds_refused_with_the_field(key, value, field):
    with pytest.raises(ProblemError, match=field.replace(".", r"\.")) as e:
        problem_from_dict(_with(key, value), path="p.toml")
    assert "\n" not in str(e.value)


def test_all_zero_weights_refused():
    raw = copy.deepcopy(BASE)
    raw["params"] = {"qp": {k: 0.0 for k in ("h0", "h1", "h2", "h3", "h4", "k1", "k2")}}
    with pytest.raises(ProblemError, match=r"params\.qp\.h1"):
        problem_from_dict(raw)


def test_shipped_problems_within_bounds():
    for name in problem_mod.list_problems():
        load_problem(name)


def test_memory_estimate_refuses_what_the_machine_lacks(monkeypatch):
    monkeypatch.setattr(checks, "available_memory", lambda: 2**20)  # 1 MiB
    with pytest.raises(ProblemError, match=r"problem\.duration: a run of .* GiB of memory"):
        problem_from_dict(BASE)
    monkeypatch.setattr(checks, "available_memory", lambda: None)  # unknown: no check
    problem_from_dict(BASE)


def test_available_memory_reads_the_machine():
    have = problem_mod.available_memory()
    assert have is None or have > 2**20


def test_deeply_nested_toml_is_a_problem_error(tmp_path: Path):
    f = tmp_path / "deep.toml"
    f.write_text("x = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(RcmkitError):
        load_problem(f)


# ---------------------------------------------------------------------------- overrides
def test_parse_override_toml_values_and_strings():
    assert parse_override("params.qp.h0=0") == ("params.qp.h0", 0)
    assert parse_override("problem.duration = 2.5") == ("problem.duration", 2.5)
    assert parse_override("limits.qd_max=[1,2,3]") == ("limits.qd_max", [1, 2, 3])
    assert parse_override("method.rcm_form=paper") == ("method.rcm_form", "paper")
    for bad in ("nokey", "=3", "a..b=1", ".a=1"):
        with pytest.raises(ProblemError, match="KEY=VALUE"):
            parse_override(bad)


def test_overrides_validated_like_the_file():
    p = load_problem("paper_sinusoid", ["params.qp.h0=0", "problem.duration=1.5"])
    assert p.qp_params.h0 == 0.0 and p.duration == 1.5 and p.qp_params.h1 == 10.0
    with pytest.raises(ProblemError, match=r"problem\.dt: must not exceed duration"):
        load_problem("paper_sinusoid", {"problem.duration": 1e-4})
    with pytest.raises(ProblemError, match=r"params\.qp\.h9: unknown key"):
        load_problem("paper_sinusoid", ["params.qp.h9=1"])
    with pytest.raises(ProblemError, match="not a table"):
        load_problem("paper_sinusoid", ["problem.name.x=1"])
    with pytest.raises(ProblemError, match=r"ticks; at most 1e\+07"):
        load_problem("paper_sinusoid", ["problem.duration=1e9"])


def test_overrides_do_not_touch_the_source():
    before = copy.deepcopy(BASE)
    apply_overrides(BASE, {"params.qp.h0": 1.0, "new.table.key": 2})
    assert before == BASE
