"""The fast path (compiled, buffered CasADi calls) gives the clear path's numbers."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from toolkit.fastpath import FastFunction, compile_enabled, dense_function
from toolkit.problem import load_problem
from toolkit.qp import param_vector, tick_symbols


@pytest.fixture(scope="module")
def problem():
    return load_problem("paper_sinusoid")


def test_compiled_tick_function_matches_clear_path(problem):
    S = tick_symbols(problem)
    outs = {**S.outputs_qp(), "W": S.W, "l": S.l}
    f = dense_function("tick_test", S.inputs, outs, ["q", "t", "qdot", "p"])
    ff = FastFunction(f, compile=True)
    if compile_enabled():
        assert ff.is_compiled
    p = param_vector(problem)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = problem.robot.random_configuration(rng, 0.2)
        t = float(rng.uniform(0, 20))
        qd = rng.normal(size=7)
        fast = {k: v.copy() for k, v in ff(q, t, qd, p).items()}
        clear = ff.call_clear(q, t, qd, p)
        for k in clear:
            scale = max(1.0, float(np.max(np.abs(clear[k]))))
            assert np.max(np.abs(fast[k] - clear[k])) <= 1e-12 * scale, k


def test_outputs_are_views_overwritten_by_next_call(problem):
    x = ca.SX.sym("x", 2)
    f = dense_function("sq", [x], {"y": x * x, "M": x @ x.T}, ["x"])
    ff = FastFunction(f, compile=False)
    out = ff(np.array([1.0, 2.0]))
    np.testing.assert_allclose(out["M"], [[1, 2], [2, 4]])
    ff(np.array([3.0, 4.0]))
    np.testing.assert_allclose(out["y"], [9, 16])  # same buffer, new values


def test_sparse_outputs_are_rejected():
    x = ca.SX.sym("x", 2)
    f = ca.Function("sp", [x], [ca.diag(x)])
    with pytest.raises(ValueError, match="sparse"):
        FastFunction(f)


def test_vm_fallback_when_compilation_disabled(monkeypatch, problem):
    monkeypatch.setenv("RCMKIT_COMPILE", "0")
    x = ca.SX.sym("x", 3)
    ff = FastFunction(dense_function("lin", [x], {"y": 2 * x}, ["x"]))
    assert not ff.is_compiled
    np.testing.assert_allclose(ff(np.ones(3))["y"], 2 * np.ones(3))
