"""Command-line interface ``rcmkit``.

Exit codes: 0 success, 2 bad input (one-line message, no traceback), 1 internal error.
Subcommands that live in their own modules are imported lazily so ``rcmkit --help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Any

from toolkit.exceptions import RcmkitError


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{s}'") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got '{s}'") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {s}")
    return v


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``rcmkit: error: ...`` and exit code 2, no usage dump."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"rcmkit: error: {self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    p = _Parser(
        prog="rcmkit",
        description="Compare VPRNN, neural dynamics, null-space and QP solvers on the RCM "
        "manipulability QP of a 7-DoF surgical arm, against an offline NLP optimum.",
    )
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           parser_class=_Parser)

    r = sub.add_parser("run", help="closed-loop run of one method on a problem")
    r.add_argument("problem", help="problem TOML file or name in problems/")
    r.add_argument("--method", "-m", default="vprnn", help="method name (see `rcmkit list`)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    r.add_argument("--out", "-o", help="write the time series to this .npz file")
    r.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    r.add_argument("--rcm-form", choices=["tangent", "paper"], help="override the RCM error form")
    r.add_argument("--progress", action="store_true", help="show a progress bar")

    c = sub.add_parser("compare", help="run every available method on the identical problem")
    c.add_argument("problem")
    c.add_argument("--methods", help="comma-separated subset (default: all available)")
    c.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    c.add_argument("--csv", help="write the comparison table here (default: compare_<problem>.csv)")
    c.add_argument("--json", action="store_true", help="print the rows as JSON")

    sub.add_parser("list", help="list methods and problems")

    ref = sub.add_parser("reference", help="offline NLP optimum (CasADi + IPOPT)")
    ref.add_argument("problem")
    ref.add_argument("--pointwise", action="store_true", help="each tick alone, multi-start")
    ref.add_argument("--out", "-o", required=True, help="output .npz file")
    ref.add_argument("--grid-dt", type=_positive_float, help="coarser time grid [s] (default: 0.01)")
    ref.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    ref.add_argument("--objective", choices=["mu", "logmu"], default="mu")
    ref.add_argument("--starts", type=_positive_int, default=8, help="pointwise multi-starts")
    ref.add_argument("--seed", type=int, default=0)
    ref.add_argument("--warm-start", help="run .npz file to warm-start from")
    ref.add_argument("--json", action="store_true", help="print the summary as JSON")

    e = sub.add_parser("export-qps", help="write a run's tick QPs as qpsolvers Problem files")
    e.add_argument("problem")
    e.add_argument("--out", "-o", required=True, help="output directory")
    e.add_argument("--every", type=_positive_int, default=100, help="keep every k-th tick")
    e.add_argument("--method", default="proxqp-warm", help="method driving the closed loop")
    e.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    e.add_argument("--solvers", help="comma-separated methods whose solutions are stored beside")
    e.add_argument("--rcm-form", choices=["tangent", "paper"])

    s = sub.add_parser("study", help="run a study and write reports/<name>/REPORT.md")
    s.add_argument("name", help="paper, solvers, optimality, convergence, robustness")
    s.add_argument("--rerun", action="store_true", help="recompute finished rows")
    s.add_argument("--quick", action="store_true", help="tiny sizes (for tests)")
    s.add_argument("--out", help="report directory (default reports/<name>)")
    s.add_argument("--jobs", type=int, default=-1, help="parallel local processes (joblib)")
    s.add_argument("--scheduler", help="Dask scheduler address tcp://host:port")

    b = sub.add_parser("bench", help="tick-time benchmark of every method, in one run")
    b.add_argument("--json", action="store_true")
    b.add_argument("--ticks", type=_positive_int, default=5000)
    b.add_argument("--methods", help="comma-separated subset")
    b.add_argument("--out", help="also write the JSON here")

    a = sub.add_parser("animate", help="GIF of the arm, tool, trocar and paths of a run file")
    a.add_argument("run_file")
    a.add_argument("--out", "-o", help="output GIF (default: RUN_FILE with .gif)")
    a.add_argument("--fps", type=_positive_int, default=20)
    a.add_argument("--frames", type=_positive_int, default=100)
    return p


def _dispatch(module: str, func: str, args: argparse.Namespace) -> int:
    mod = importlib.import_module(module)
    return int(getattr(mod, func)(args) or 0)


def cmd_run(args: argparse.Namespace) -> int:
    """``rcmkit run``."""
    from toolkit.problem import load_problem
    from toolkit.simulate import run

    problem = load_problem(args.problem)
    if args.duration:
        problem = problem.with_(duration=args.duration)
    if args.rcm_form:
        problem = problem.with_(rcm_form=args.rcm_form)
    from toolkit.solvers import make_method

    method = make_method(args.method, problem)
    res = run(problem, method, progress=args.progress)
    if args.out:
        res.save(args.out)
    if args.json:
        print(json.dumps(res.summary))
    else:
        s = res.summary
        print(f"{s['method']} on {s['problem']}: {s['ticks']} ticks, "
              f"tracking max {s['tracking_error_max_m']:.3e} m, RCM max {s['rcm_error_max_m']:.3e} m, "
              f"mu mean {s['manipulability_mean']:.4f}, tick median {s['tick_us_median']:.1f} us, "
              f"status {s['status_counts']}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    """``rcmkit list``."""
    from toolkit.problem import list_problems
    from toolkit.solvers import available_methods

    print("methods:")
    for m in available_methods():
        print(f"  {m}")
    print("problems:")
    for name in list_problems():
        print(f"  {name}")
    return 0


COMMANDS: dict[str, Any] = {
    "run": cmd_run,
    "list": cmd_list,
    "compare": lambda a: _dispatch("toolkit.compare", "compare_command", a),
    "reference": lambda a: _dispatch("toolkit.nlp", "reference_command", a),
    "export-qps": lambda a: _dispatch("toolkit.export", "export_qps_command", a),
    "study": lambda a: _dispatch("toolkit.study", "study_command", a),
    "bench": lambda a: _dispatch("toolkit.bench", "bench_command", a),
    "animate": lambda a: _dispatch("toolkit.animate", "animate_command", a),
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rcmkit`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except RcmkitError as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"rcmkit: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rcmkit: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # internal error: exit 1, traceback only with --debug
        if args.debug:
            raise
        print(f"rcmkit: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
