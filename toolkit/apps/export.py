"""``rcmkit export-qps``: a closed-loop run's tick QPs as qpsolvers files, a qpbenchmark test set.

Output directory layout::

    DIR/tick_00010.npz                 reduced QP of tick 10 (qpsolvers.Problem.load reads it:
                                       P, q, A, b, lb, ub; G, h None), plus the state
                                       (state_q, state_t), the RCM form and per-tick metrics
    DIR/tick_00010.<method>.npz        a method's solution there: x (7,), y, z_box (when the
                                       method has them), status, residuals, times
    DIR/rcmkit_qps.py                  qpbenchmark test set over the tick_*.npz problems
    DIR/manifest.json                  problem, driving method, ticks, files, versions
    DIR/README.md                      how to use all this

The run is driven by ``--method`` (default ``proxqp-warm``); every ``--every``-th tick's
state is kept, its QP is rebuilt exactly (:class:`toolkit.tickqp.TickQPBuilder`) at the stored
(q_k, t_k) and saved. The driving method's own tick solution is stored beside it, and each
method of ``--solvers`` is asked for its solution at the same state through the common
method interface (``reset(q_k)`` before each exported tick, so warm-started methods solve
cold).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import ExportError
from toolkit.core.runfile import dumps, writable_parent
from toolkit.methods.base import TickSolution
from toolkit.problem import Problem
from toolkit.tickqp import TickQPBuilder

TEST_SET_FILE = "rcmkit_qps.py"

_TEST_SET_SOURCE = '''#!/usr/bin/env python3
"""qpbenchmark test set over the tick QPs written by `rcmkit export-qps` (generated file).

Run it unchanged with qpbenchmark:

    qpbenchmark {fname} run --results-path results/rcmkit_qps.csv --author NAME
    python {fname} run --author NAME          # results in results/rcmkit_qps.csv
"""

import contextlib
import fcntl
import os
from typing import Iterator

import qpbenchmark
from qpbenchmark import Problem
from qpbenchmark.benchmark import main


class RcmkitQps(qpbenchmark.TestSet):
    """Reduced tick QPs of an rcmkit closed-loop run (dense, 7 variables)."""

    data_dir: str

    @property
    def description(self) -> str:
        """Description of the test set."""
        return {description!r}

    @property
    def title(self) -> str:
        """Report title."""
        return {title!r}

    @property
    def sparse_only(self) -> bool:
        """Dense problems: every solver takes them."""
        return False

    def __init__(self):
        """Initialize test set."""
        super().__init__()
        self.data_dir = os.path.dirname(os.path.abspath(__file__))

    def __iter__(self) -> Iterator[Problem]:
        """Yield the tick problems in tick order (solution files are skipped)."""
        for fname in sorted(os.listdir(self.data_dir)):
            if fname.startswith("tick_") and fname.endswith(".npz") and fname.count(".") == 1:
                yield Problem.load(os.path.join(self.data_dir, fname))


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    os.makedirs(os.path.join(here, "results"), exist_ok=True)
    main(test_set_path=os.path.abspath(__file__),
         results_path=os.path.join(here, "results", "rcmkit_qps.csv"))
'''



def tick_name(k: int) -> str:
    """File stem of tick ``k``: ``tick_00010``."""
    return f"tick_{k:05d}"


def save_solution(path: Path, sol: TickSolution, method: str) -> None:
    """Write a method's tick solution: x, y, z_box (when known), status, residuals, times."""
    arrays: dict[str, Any] = {"x": np.asarray(sol.x, dtype=float), "status": str(sol.status),
                              "method": method, "build_time": sol.build_time,
                              "solve_time": sol.solve_time}
    if sol.y is not None:
        arrays["y"] = np.asarray(sol.y, dtype=float)
    if sol.z_box is not None:
        arrays["z_box"] = np.asarray(sol.z_box, dtype=float)
    for key in ("primal_residual", "dual_residual", "duality_gap"):
        v = getattr(sol, key)
        if v is not None:
            arrays[key] = float(v)
    np.savez(path, **arrays)


def check_export_dir(out: str | Path, replace: bool = False) -> Path:
    """Validate the output folder of an export before anything is computed.

    Raises:
        ExportError: an empty path, a path that exists and is not a folder, a non-empty
            folder without ``replace``, or a place where no folder can be created.
    """
    if str(out).strip() == "":
        raise ExportError("--out must name a folder, got an empty path")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not replace:
        raise ExportError(f"--out {out} is not empty; pass --replace to replace its contents")
    problem = writable_parent(out)
    if problem is not None:
        raise ExportError(f"--out {out}: {problem}")
    return out


def export_qps(problem: Problem, out: str | Path, every: int = 100,
               method: str = "proxqp-warm", solvers: list[str] | None = None,
               progress: bool = False, replace: bool = False) -> dict[str, Any]:
    """Run ``method`` in closed loop and export every ``every``-th tick (see module docstring).

    Args:
        problem: the scenario (duration and RCM form already applied).
        out: output directory (created).
        every: keep ticks 0, every, 2 every, ...
        method: the method driving the closed loop.
        solvers: methods whose solutions are stored beside each exported QP.
        progress: progress bar for the run.
        replace: replace the contents of a non-empty ``out`` (refused otherwise).

    The export is atomic: every file is written into a temporary folder beside ``out``
    (``.<name>.export-*``), which is renamed onto ``out`` at the end; an interrupted export
    leaves ``out`` as it was, and a replaced folder never mixes stale files with new ones.

    Returns:
        The manifest (also written to ``out/manifest.json``).

    Raises:
        ExportError: ``out`` is not a usable folder (:func:`check_export_dir`), or
            ``every`` < 1.
        UnknownMethodError, SolverNotFound: a method name is not available.
    """
    from toolkit.methods.registry import make_method

    final = check_export_dir(out, replace)
    if every < 1:
        raise ExportError(f"--every must be >= 1, got {every}")
    solvers = [s for s in (solvers or []) if s]
    driver = make_method(method, problem)
    others = {name: make_method(name, problem) for name in solvers}  # validates names early
    parent = final.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    with _export_lock(parent, final.name):
        out = Path(tempfile.mkdtemp(dir=parent, prefix=f".{final.name}.export-"))
        try:
            manifest = _export_into(out, problem, every, method, solvers, driver, others, progress)
            os.chmod(out, 0o755)  # mkdtemp creates 0700; an export is a shared folder
            _swap_in(out, final)
        except BaseException:
            shutil.rmtree(out, ignore_errors=True)
            raise
    return manifest


@contextlib.contextmanager
def _export_lock(parent: Path, name: str) -> Iterator[None]:
    """Hold ``.<name>.lock`` beside the target for one export; remove stale temporaries.

    With the lock held no other export of this target runs, so the temporary folders
    ``.<name>.export-*`` and ``.<name>.old-*`` left by an export that was killed are stale
    and removed. A second export of the same target meanwhile stops with an ExportError.
    """
    lock = parent / f".{name}.lock"
    f = open(lock, "a+", encoding="ascii")  # noqa: SIM115 - held throughout
    held = False
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ExportError(f"another export to {parent / name} is running; wait for it to "
                              "finish") from None
        held = True
        for stale in [*parent.glob(f".{name}.export-*"), *parent.glob(f".{name}.old-*")]:
            shutil.rmtree(stale, ignore_errors=True)
        yield
    finally:
        if held:  # removed while still held: a concurrent export fails at once, never waits
            with contextlib.suppress(OSError):
                lock.unlink()
        f.close()


def _swap_in(tmp: Path, final: Path) -> None:
    """Rename the finished folder ``tmp`` onto ``final`` (an old ``final`` is removed)."""
    if final.exists():
        old = Path(tempfile.mkdtemp(dir=tmp.parent, prefix=f".{final.name}.old-"))
        os.replace(final, old / "x")
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _export_into(out: Path, problem: Problem, every: int, method: str, solvers: list[str],
                 driver: Any, others: dict[str, Any], progress: bool) -> dict[str, Any]:
    """Run and write every file of the export into the (temporary) folder ``out``."""
    from toolkit.core.provenance import versions
    from toolkit.sim.loop import run

    kept: dict[int, TickSolution] = {}

    def on_tick(k: int, sol: TickSolution) -> None:
        if k % every == 0:
            kept[k] = sol

    t0 = time.perf_counter()
    res = run(problem, driver, progress=progress, on_tick=on_tick)
    run_s = time.perf_counter() - t0
    builder = TickQPBuilder(problem, compile=False)
    ticks = []
    for k in sorted(kept):
        t = float(res.series["t"][k])
        q = np.asarray(res.series["q"][k], dtype=float)
        stem = tick_name(k)
        qp = builder.build(q, t, paper=True)
        qp.info["tick"] = np.asarray(k)
        qp.save(out / f"{stem}.npz")
        entry: dict[str, Any] = {"tick": k, "t": t, "file": f"{stem}.npz", "solutions": {}}
        sols = {method: kept[k]}
        for name in solvers:
            if name == method:
                continue
            m = others[name]
            m.reset(q)  # cold at each exported tick (clears any warm start)
            sols[name] = m.step(k, t, q)
        for name, sol in sols.items():
            fname = f"{stem}.{name}.npz"
            save_solution(out / fname, sol, name)
            entry["solutions"][name] = {"file": fname, "status": str(sol.status),
                                        "kkt_residual": sol.kkt_residual}
        ticks.append(entry)

    manifest = {
        "format": "rcmkit export-qps 1",
        "problem": problem.meta(),
        "rcm_form": builder.rcm_form.value,
        "method": method,
        "method_meta": driver.meta(),
        "solvers": solvers,
        "every": every,
        "n_ticks_run": problem.n_ticks,
        "run_seconds": run_s,
        "run_summary": res.summary,
        "qp": "min 1/2 x'Px + q'x s.t. Ax = b, lb <= x <= ub (x = q_dot [rad/s], 7 variables; "
              "no G, h); paper form W, l also stored",
        "test_set": TEST_SET_FILE,
        "ticks": ticks,
        "versions": versions(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    (out / "manifest.json").write_text(dumps(manifest, indent=2) + "\n")
    title = f"rcmkit tick QPs: {problem.name} ({builder.rcm_form} RCM form)"
    desc = (f"Reduced tick QPs (DESIGN 2.4) of a {problem.duration:g} s closed-loop run of "
            f"'{method}' on {problem.name}, every {every}-th tick; 7 variables, "
            f"{builder.m_eq} equalities, joint-limit box.")
    (out / TEST_SET_FILE).write_text(_TEST_SET_SOURCE.format(
        fname=TEST_SET_FILE, description=desc, title=title))
    (out / "README.md").write_text(_readme(problem, method, every, solvers, ticks, builder))
    return manifest


def _readme(problem: Problem, method: str, every: int, solvers: list[str], ticks: list,
            builder: TickQPBuilder) -> str:
    names = ", ".join(f"`{s}`" for s in [method, *[s for s in solvers if s != method]])
    return f"""# Tick QPs of `{problem.name}`

Exported by `rcmkit export-qps`: {len(ticks)} reduced tick QPs (every {every}-th tick of a
{problem.duration:g} s closed-loop run driven by `{method}`, RCM form `{builder.rcm_form}`).

    minimise 1/2 x'Px + q'x   s.t.  A x = b,  lb <= x <= ub      (x = joint velocity, rad/s)

* `tick_KKKKK.npz`: the QP, in the keys of `qpsolvers.Problem.save` (P, q, G, h, A, b, lb,
  ub; G and h absent, stored as qpsolvers stores None), plus `state_q`, `state_t`,
  `rcm_form`, the paper form `W`, `l` and per-tick metrics (`info_*`). Load with
  `qpsolvers.Problem.load(path)` or `toolkit.tickqp.TickQPAtState.load(path)`.
* `tick_KKKKK.<method>.npz`: the solution of {names}: `x`, and when the method has them
  `y` (equality duals), `z_box` (box duals, > 0 at the upper bound), `status`, residuals.
* `{TEST_SET_FILE}`: a qpbenchmark test set over these problems:

      qpbenchmark {TEST_SET_FILE} run --results-path results/rcmkit_qps.csv --author NAME
      python {TEST_SET_FILE} run --author NAME

  (qpbenchmark needs a results path to write its report; the second form sets one.)
* `manifest.json`: problem, methods, statuses, versions.
"""

