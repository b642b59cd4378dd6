"""The NMPC's solver plumbing: CasADi nlpsol statuses in the toolkit's words, buffered calls.

:func:`map_status` turns a solver's ``stats()`` into a :class:`~toolkit.methods.base.Status`;
:class:`BufferedSolver` calls an ``nlpsol`` through preallocated numpy buffers (CasADi's
buffer API), so a tick converts and allocates nothing.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from toolkit.methods.base import Status

_UNIFIED = {
    "SOLVER_RET_SUCCESS": Status.OPTIMAL,
    "SOLVER_RET_LIMITED": Status.INACCURATE,
    "SOLVER_RET_INFEASIBLE": Status.INFEASIBLE,
}
_INACCURATE_STATUSES = frozenset({"Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded",
                                  "Maximum_CpuTime_Exceeded", "Maximum_WallTime_Exceeded",
                                  "Search_Direction_Becomes_Too_Small"})
_INFEASIBLE_STATUSES = frozenset({"Infeasible_Problem_Detected"})


def map_status(stats: dict[str, Any]) -> Status:
    """The toolkit :class:`Status` of a CasADi nlpsol ``stats()`` dict.

    ``Solve_Succeeded`` / unified success -> OPTIMAL; max-iterations, acceptable level and
    other limits -> INACCURATE; infeasible -> INFEASIBLE; anything else -> FAILED.
    """
    rs = str(stats.get("return_status", ""))
    if rs in _INACCURATE_STATUSES:
        return Status.INACCURATE
    if rs in _INFEASIBLE_STATUSES:
        return Status.INFEASIBLE
    if rs == "Solve_Succeeded":
        return Status.OPTIMAL
    return _UNIFIED.get(str(stats.get("unified_return_status", "")), Status.FAILED)



class BufferedSolver:
    """An nlpsol called through preallocated numpy buffers (no conversion, no allocation).

    Inputs ``x0, p, lbx, ubx, lbg, ubg`` and the multipliers' warm start ``lam0 = [lam_x0;
    lam_g0]`` are arrays the caller fills in place; :meth:`solve` evaluates and leaves the
    solution in ``x, f, g`` and ``lam = [lam_x; lam_g]`` (overwritten by the next solve).
    :meth:`stats` is the solver's ``stats()`` of the last evaluation; calling the object
    with keywords is the plain (clear) CasADi call.
    """

    def __init__(self, function: ca.Function):
        self.function = function
        nw, ng = function.nnz_in("x0"), function.nnz_in("lbg")
        self.nw, self.ng = nw, ng
        self._buf, self._eval = function.buffer()
        self.x0, self.p = np.zeros(nw), np.zeros(function.nnz_in("p"))
        self.lbx, self.ubx = np.zeros(nw), np.zeros(nw)
        self.lbg, self.ubg = np.zeros(ng), np.zeros(ng)
        self.lam0 = np.zeros(nw + ng)
        self.x, self.f, self.g = np.zeros(nw), np.zeros(1), np.zeros(ng)
        self.lam = np.zeros(nw + ng)
        self.lam_p = np.zeros(function.nnz_out("lam_p"))
        ins = {"x0": self.x0, "p": self.p, "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg,
               "ubg": self.ubg, "lam_x0": self.lam0[:nw], "lam_g0": self.lam0[nw:]}
        outs = {"x": self.x, "f": self.f, "g": self.g, "lam_x": self.lam[:nw],
                "lam_g": self.lam[nw:], "lam_p": self.lam_p}
        for i in range(function.n_in()):
            self._buf.set_arg(i, memoryview(ins[function.name_in(i)]))  # type: ignore[arg-type]
        for i in range(function.n_out()):
            self._buf.set_res(i, memoryview(outs[function.name_out(i)]))  # type: ignore[arg-type]

    def solve(self) -> dict[str, Any]:
        """Solve at the current input buffers; returns the solver's stats."""
        self._eval()
        return self._buf.stats()

    def stats(self) -> dict[str, Any]:
        """The solver's ``stats()`` of the last buffered evaluation."""
        return self._buf.stats()

    def __call__(self, **kwargs: Any) -> dict[str, Any]:
        """The plain CasADi call (keywords as ``casadi.nlpsol``'s)."""
        return self.function(**kwargs)

