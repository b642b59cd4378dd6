"""Command-line interface ``rcmkit``.

Exit codes: 0 success, 2 bad input (one-line message, no traceback), 1 internal error,
3 ran, but the method failed (``rcmkit run``: the run's success rate is below
:data:`toolkit.methods.outcome.RUN_SUCCESS_MIN`, one line on stderr says why; the output is
still written), 130 interrupted (SIGINT), 143 terminated (SIGTERM), 141 (128 + SIGPIPE, the
shell's convention) when the reader of stdout went away (``rcmkit run ... --json | head -c
10``): rcmkit then stops quietly, without a message.
Every output path (``--out``, ``--csv``) is validated before any computation starts.
Problem overrides (``--set KEY=VALUE``, ``--duration``, ``--rcm-form``) go through
:func:`toolkit.problem.load_problem` and are validated exactly like the file's values.
Every subcommand's handler lives here: it parses its arguments, calls plain library
functions (which return data and never print), prints and returns the exit code. The
parser maps each subcommand to its handler (``set_defaults(handler=...)``); the library
modules are imported inside the handlers so ``rcmkit --help`` is fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from toolkit.core.exceptions import RcmkitError
from toolkit.experiments.study import STUDIES, jobs_arg

if TYPE_CHECKING:
    from toolkit.problem import Problem


#: Exit code of a command that ran but whose method failed (:mod:`toolkit.methods.outcome`).
EXIT_METHOD_FAILED = 3


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{s}'") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a problem key (dotted TOML key, VALUE in TOML syntax, e.g. "
                        "params.qp.h0=0); repeatable; validated like the file")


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
    r.add_argument("--regime", choices=["kinematic", "dynamic"],
                   help="override the problem's [dynamics] regime")
    r.add_argument("--stop-at-limit", action="store_true",
                   help="stop the run at the first tick that leaves the robot's hard limits")
    _add_set(r)
    r.set_defaults(handler=run_command)

    c = sub.add_parser("compare", help="run every available method on the identical problem")
    c.add_argument("problem")
    c.add_argument("--methods", help="comma-separated subset (default: all available)")
    c.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    c.add_argument("--csv", help="write the comparison table here (default: compare_<problem>.csv)")
    c.add_argument("--json", action="store_true", help="print the rows as JSON")
    c.add_argument("--regime", choices=["kinematic", "dynamic"],
                   help="override the problem's [dynamics] regime")
    _add_set(c)
    c.set_defaults(handler=compare_command)

    sub.add_parser("list", help="list methods and problems").set_defaults(handler=list_command)

    ref = sub.add_parser("reference", help="offline NLP optimum (CasADi + IPOPT)")
    ref.add_argument("problem")
    ref.add_argument("--pointwise", action="store_true", help="each tick alone, multi-start")
    ref.add_argument("--out", "-o", required=True, help="output .npz file")
    ref.add_argument("--grid-dt", type=_positive_float, help="coarser time grid [s] (default: 0.01)")
    ref.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    ref.add_argument("--objective", choices=["mu", "logmu", "mu_rcm", "logmu_rcm"], default=None,
                     help="what the optimum maximises (default: the problem's [params.qp] t3, mu or mu_rcm)")
    ref.add_argument("--starts", type=_positive_int, default=8, help="pointwise multi-starts")
    ref.add_argument("--seed", type=int, default=0)
    ref.add_argument("--warm-start", help="run .npz file to warm-start from")
    ref.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_set(ref)
    ref.set_defaults(handler=reference_command)

    e = sub.add_parser("export-qps", help="write a run's tick QPs as qpsolvers Problem files")
    e.add_argument("problem")
    e.add_argument("--out", "-o", required=True, help="output directory")
    e.add_argument("--every", type=_positive_int, default=100, help="keep every k-th tick")
    e.add_argument("--method", default="proxqp-warm", help="method driving the closed loop")
    e.add_argument("--duration", type=_positive_float, help="override the problem duration [s]")
    e.add_argument("--solvers", help="comma-separated methods whose solutions are stored beside")
    e.add_argument("--rcm-form", choices=["tangent", "paper"])
    e.add_argument("--replace", action="store_true",
                   help="replace the contents of a non-empty --out folder")
    _add_set(e)
    e.set_defaults(handler=export_qps_command)

    s = sub.add_parser("study", help="run a study and write reports/<name>/REPORT.md")
    s.add_argument("name", help=", ".join(STUDIES))
    s.add_argument("--rerun", action="store_true", help="recompute finished rows")
    s.add_argument("--quick", action="store_true", help="tiny sizes (for tests)")
    s.add_argument("--out", help="report directory (default reports/<name>)")
    s.add_argument("--jobs", type=jobs_arg, default=-1,
                   help="parallel local processes (joblib; -1: all cores)")
    s.add_argument("--scheduler", help="Dask scheduler address tcp://host:port")
    s.add_argument("--methods", help="extra methods a,b run beside the study's own (plugins too)")
    s.add_argument("--regime", choices=["kinematic", "dynamic"],
                   help="run the study's runs in this regime (default: the study's own choice)")
    s.set_defaults(handler=study_command)

    b = sub.add_parser("bench", help="tick-time benchmark of every method, in one run")
    b.add_argument("--json", action="store_true")
    b.add_argument("--ticks", type=_positive_int, default=5000)
    b.add_argument("--methods", help="comma-separated subset")
    b.add_argument("--out", help="also write the JSON here")
    b.add_argument("--no-batched", action="store_true", help="skip the batched VPRNN runs")
    b.add_argument("--no-reference", action="store_true", help="skip the trajectory reference")
    b.add_argument("--no-dynamic", action="store_true", help="skip the dynamic-regime run")
    b.set_defaults(handler=bench_command)

    a = sub.add_parser("animate", help="GIF of the arm, tool, trocar and paths of a run file")
    a.add_argument("run_file")
    a.add_argument("--out", "-o", help="output GIF (default: RUN_FILE with .gif)")
    a.add_argument("--fps", type=_positive_int, default=20)
    a.add_argument("--frames", type=_positive_int, default=100)
    a.set_defaults(handler=animate_command)

    v = sub.add_parser("view", help="interactive 3-D page of run files (arm, tool, trocar, paths)")
    v.add_argument("run_files", nargs="+", metavar="RUN_FILE", help="run files, one colour each")
    v.add_argument("--html", help="write the self-contained page here (default: a temporary "
                                  "page opened in the default browser)")
    v.add_argument("--fps", type=_positive_float, default=30.0,
                   help="display frames per second of run time (the data is not resampled)")
    v.add_argument("--max-frames", type=_positive_int, default=1200, help="cap on display frames")
    v.add_argument("--meshes", choices=["visual", "collision"], default="visual",
                   help="which URDF geometry draws the links (where the URDF has meshes)")
    v.set_defaults(handler=view_command)
    return p


# ---------------------------------------------------------------------------- handlers
def _problem(args: argparse.Namespace) -> Problem:
    """The problem of ``args.problem`` with its ``--set``, ``--duration``, ``--rcm-form``.

    The overrides are applied to the file before validation, so a duration shorter than
    dt, or one beyond the tick cap or the memory estimate, is refused like the file's own.
    """
    from toolkit.problem import load_problem

    overrides = list(getattr(args, "set", None) or [])
    if getattr(args, "duration", None):
        overrides.append(f"problem.duration={float(args.duration)!r}")
    if getattr(args, "rcm_form", None):
        overrides.append(f'method.rcm_form="{args.rcm_form}"')
    if getattr(args, "regime", None):
        overrides.append(f'dynamics.regime="{args.regime}"')
    return load_problem(args.problem, overrides=overrides or None)


def _dumps(obj: object, **kwargs: object) -> str:
    """Strict JSON (no NaN/Infinity: ``null`` plus ``non_finite_fields``)."""
    from toolkit.core.runfile import dumps

    return dumps(obj, **kwargs)


def _check_methods(names: list[str] | None) -> None:
    """Refuse an unknown method name before anything runs (exit 2).

    Raises:
        UnknownMethodError: a name that is no method (``qp-``/``cvxpy-`` names of solvers not
            installed here pass: they get a ``not_installed`` row).
        UsageError: an empty list.
    """
    if names is None:
        return
    from toolkit.core.exceptions import UnknownMethodError, UsageError
    from toolkit.methods.registry import REGISTRY, available_methods

    if not names:
        raise UsageError("--methods lists no method")
    for m in names:
        # qp-<solver> / cvxpy-<SOLVER> of a solver missing here: a "not_installed" row;
        # a built-in name imports no plugin (REGISTRY looks plugins up only when needed)
        if m not in REGISTRY and not m.startswith(("qp-", "cvxpy-")):
            raise UnknownMethodError(m, available_methods())


def safe_name(name: str) -> str:
    """``name`` as one file name in the working directory (:func:`toolkit.core.files.safe_file_name`)."""
    from toolkit.core.files import safe_file_name

    return safe_file_name(name, "problem")


def _names(csv_list: str | None) -> list[str] | None:
    """``a, b,c`` -> ``["a", "b", "c"]``; None or empty -> None."""
    if not csv_list:
        return None
    return [m.strip() for m in csv_list.split(",") if m.strip()]


def run_command(args: argparse.Namespace) -> int:
    """``rcmkit run PROBLEM [--method M] [--json] [--out FILE] [--duration S] [--rcm-form F]``."""
    from toolkit.core.runfile import check_derived_file, check_output_file, derived_path
    from toolkit.methods.registry import make_method
    from toolkit.sim.loop import MODEL_SIGNATURE, run

    if args.out is not None:
        check_output_file(args.out, "--out")
    problem = _problem(args)
    if args.out is not None and problem.dynamics.regime == "dynamic":
        # the model written beside the run file, checked before anything is computed
        check_derived_file(derived_path(args.out, ".urdf"), "--out", MODEL_SIGNATURE)
    method = make_method(args.method, problem)
    _plugin_warnings([args.method])
    res = run(problem, method, progress=args.progress,
              stop_at_limit=bool(getattr(args, "stop_at_limit", False)))
    if args.out is not None:
        res.save(args.out)
    if args.json:
        print(_dumps(res.summary))
    else:
        s = res.summary
        print(f"{s['method']} on {s['problem']}: {s['ticks']} ticks, "
              f"tracking max {s['tracking_error_max_m']:.3e} m, RCM max {s['rcm_error_max_m']:.3e} m, "
              f"mu mean {s['manipulability_mean']:.4f}, tick median {s['tick_us_median']:.1f} us, "
              f"status {s['status_counts']}"
              + ("" if s["first_limit_violation_s"] is None else
                 f"; hard limits first left at t = {s['first_limit_violation_s']:g} s"
                 + (" (run stopped there)" if s.get("stopped_at_limit") else "")))
        if s.get("regime") == "dynamic":
            print(f"dynamic regime: max |tau| {s['tau_abs_max_nm']:.2f} N m, saturated ticks "
                  f"{s['saturated_ticks']}, incision force max {s['incision_force_max']:.3f} N "
                  f"rms {s['incision_force_rms']:.3f} N"
                  + (f"; ENDED EARLY: {s['end_reason']}" if s.get("ended_early") else ""))
    if res.summary.get("method_failed"):
        print(f"rcmkit: {res.summary['method']} failed on {res.summary['problem']}: "
              f"{res.summary['failure']}", file=sys.stderr)
        return EXIT_METHOD_FAILED
    return 0


def _plugin_warnings(names: list[str] | None = None) -> None:
    """One stderr line per plugin problem (about ``names`` only, when given)."""
    from toolkit.methods.registry import REGISTRY

    for pp in REGISTRY.failures(names):
        print(f"rcmkit: warning: {pp.line()}", file=sys.stderr)


def list_command(args: argparse.Namespace) -> int:
    """``rcmkit list``: the methods with their origin, and the shipped problems.

    A broken plugin is one line on stderr (the exit code stays 0).
    """
    from toolkit.methods.registry import REGISTRY
    from toolkit.problem import list_problems

    entries = REGISTRY.entries()
    width = max((len(n) for n in entries), default=0) + 2
    kinds = {"builtin": "built-in", "plugin": "plugin", "runtime": "run time"}
    print("methods:")
    for name, e in entries.items():
        origin = e.origin if e.kind == "runtime" else f"{kinds[e.kind]}: {e.origin}"
        print(f"  {name:<{width}}{origin}")
    for name, hint in REGISTRY.unavailable().items():
        print(f"  {name:<{width}}unavailable: {hint}")
    _plugin_warnings()
    print("problems:")
    for name in list_problems():
        print(f"  {name}")
    return 0


def compare_command(args: argparse.Namespace) -> int:
    """``rcmkit compare``: run, print the table, write the CSV (and JSON with --json)."""
    from toolkit.apps.compare import compare, format_table, write_csv
    from toolkit.core.runfile import check_output_file

    csv_arg = getattr(args, "csv", None)
    if csv_arg is not None:
        check_output_file(csv_arg, "--csv")
    methods = _names(getattr(args, "methods", None))
    if getattr(args, "methods", None) is not None:
        _check_methods(methods or [])
    problem = _problem(args)
    # The default name comes from the problem file: sanitised, always in the working folder.
    path = Path(csv_arg) if csv_arg is not None else Path(f"compare_{safe_name(problem.name)}.csv")
    check_output_file(path, "--csv")
    _plugin_warnings(methods)
    rows = compare(problem, methods)
    write_csv(rows, path)
    if getattr(args, "json", False):
        print(_dumps(rows))
    else:
        print(f"{problem.name}: {problem.duration:g} s at dt = {problem.dt:g} s, "
              f"{len(rows)} methods")
        print(format_table(rows))
        print(f"written: {path}")
    return 0


def reference_command(args: argparse.Namespace) -> int:
    """``rcmkit reference PROBLEM [--pointwise] --out FILE ...``.

    Writes the reference (always, even after a failed solve: IPOPT's last iterate), prints
    one line (or the summary JSON with ``--json``), and returns 0 if IPOPT reported
    Solve_Succeeded / Solved_To_Acceptable_Level (pointwise: at every tick), else 1.

    Raises:
        RcmkitError: bad problem, grid or warm-start file (exit 2 via the CLI).
    """
    from toolkit.core.exceptions import NLPError
    from toolkit.core.runfile import check_output_file
    from toolkit.reference import DEFAULT_GRID_DT, pointwise_reference, save_reference, trajectory_reference
    from toolkit.reference.transcription import objective_for_t3

    check_output_file(args.out, "--out")
    problem = _problem(args)
    grid_dt = getattr(args, "grid_dt", None) or DEFAULT_GRID_DT
    objective = getattr(args, "objective", None) or objective_for_t3(problem)
    warm = getattr(args, "warm_start", None)
    if warm is not None and not Path(warm).is_file():
        raise NLPError(f"warm-start file not found: {warm}")
    if getattr(args, "pointwise", False):
        res = pointwise_reference(problem, grid_dt, objective, starts=int(args.starts),
                                  seed=int(args.seed), base=warm)
    else:
        res = trajectory_reference(problem, grid_dt, objective, warm_start=warm)
    save_reference(args.out, problem, res, {"command": "reference"})
    summary = res.summary()
    if getattr(args, "json", False):
        print(_dumps({"problem": problem.name, "out": str(args.out), **summary}))
    else:
        print(f"reference ({res.kind}, objective {res.objective}) on {problem.name}: "
              f"status {res.status}, {res.iterations} iterations, "
              f"{res.timings['t_wall_total']:.2f} s wall; {len(res.t)} points at "
              f"{res.grid_dt:g} s; mu mean {summary['manipulability_mean']:.5f}, "
              f"min {summary['manipulability_min']:.5f}; constraint violation "
              f"{res.violation['max']:.2e}; wrote {args.out}"
              + (f"; per-tick status {res.info['status_counts']}" if res.kind == "pointwise"
                 else ""))
    if not res.success:
        print(f"rcmkit: reference not solved: {res.status} (partial result written to "
              f"{args.out})", file=sys.stderr)
        return 1
    return 0


def export_qps_command(args: argparse.Namespace) -> int:
    """``rcmkit export-qps PROBLEM --out DIR [--every K] [--method M] [--solvers a,b]``."""
    from toolkit.apps.export import TEST_SET_FILE, check_export_dir, export_qps

    replace = bool(getattr(args, "replace", False))
    check_export_dir(args.out, replace)
    solvers = _names(args.solvers) or []
    _check_methods([args.method, *solvers])
    problem = _problem(args)
    man = export_qps(problem, args.out, every=args.every, method=args.method, solvers=solvers,
                     replace=replace)
    n = len(man["ticks"])
    print(f"wrote {n} tick QPs of {problem.name} ({man['rcm_form']} form, driven by "
          f"{args.method}) to {args.out}; qpbenchmark test set {TEST_SET_FILE}")
    return 0


def study_command(args: argparse.Namespace) -> int:
    """``rcmkit study NAME [--rerun] [--quick] [--out DIR] [--jobs N] [--scheduler ADDR]``."""
    from toolkit.experiments.study import load_study, study_argv

    mod = load_study(args.name)
    return int(mod.main(study_argv(args)) or 0)


def bench_command(args: argparse.Namespace) -> int:
    """``rcmkit bench [--json] [--ticks N] [--methods a,b] [--out FILE]``."""
    from toolkit.apps.bench import bench
    from toolkit.core.exceptions import UnknownMethodError
    from toolkit.core.runfile import atomic_write_bytes, check_output_file
    from toolkit.methods.registry import REGISTRY, available_methods

    if args.out is not None:
        check_output_file(args.out, "--out")
    methods = _names(args.methods)
    if methods is not None:
        for m in methods:
            if m not in REGISTRY:
                raise UnknownMethodError(m, available_methods())
    report = bench(ticks=args.ticks, methods=methods, progress=not args.json,
                   batched=not args.no_batched, reference=not args.no_reference,
                   dynamic=not args.no_dynamic)
    text = _dumps(report, indent=2)
    if args.out:
        atomic_write_bytes(args.out, lambda f: f.write(text.encode()))
    if args.json:
        print(text)
    else:
        print(f"machine: {report['machine']['cpu']} ({report['machine']['cores']} cores)")
        print("floor [us]: " + ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}"
                                         for k, v in report["floor"].items()))
        print(f"{'method':<22}{'median us':>10}{'p99 us':>10}{'max us':>10}{'setup s':>9}"
              "   floors us (QP data + solver | compiled tick) and overhead")
        for k, v in report["methods"].items():
            if "median_us" in v:
                fl = v.get("floor") or {}
                extra = ("   " + " + ".join(f"{x:.1f}" for x in fl.values())
                         + f"; {v['overhead_us']:.1f} ({v['overhead_ratio']:.1f}x)") if fl else ""
                print(f"{k:<22}{v['median_us']:>10.1f}{v['p99_us']:>10.1f}{v['max_us']:>10.0f}"
                      f"{v['setup_s']:>9.3f}{extra}")
            else:
                print(f"{k:<22}  {v.get('error')}")
        print("ratios: " + ", ".join(f"{k} {v:.1f}" for k, v in report["ratios"].items()
                                     if k.split("/")[1] != report.get("fastest_qp")
                                     or k.startswith(("cvxpy-", "qp-"))))
        dyn = report.get("dynamic", {})
        if "loop" in dyn:
            print(f"dynamic regime ({dyn['simulated_s']:g} s at 1 kHz): real-time factor "
                  f"{dyn['loop']['real_time_factor']:.2f}x plant + controller, "
                  f"{dyn['vprnn']['real_time_factor']:.2f}x with VPRNN")
        for t in report["targets"]:
            print(f"[{'x' if t['met'] else ' '}] {t['target']}: {t['note']}")
    return 0


def animate_command(args: argparse.Namespace) -> int:
    """``rcmkit animate RUN_FILE [--out GIF] [--fps N] [--frames N]``.

    Raises:
        AnimateError: bad run file or output path (exit code 2).
    """
    from toolkit.apps.animate import animate, load_run
    from toolkit.core.exceptions import AnimateError

    run_file = Path(args.run_file)
    out_arg = getattr(args, "out", None)
    if out_arg is not None and not str(out_arg).strip():
        raise AnimateError("--out must name a .gif file, got an empty path")
    out = Path(out_arg) if out_arg is not None else run_file.with_suffix(".gif")
    if out.suffix.lower() != ".gif":
        raise AnimateError(f"--out must be a .gif file, got '{out}'")
    from toolkit.core.runfile import check_output_file

    check_output_file(out, "--out")
    series, meta = load_run(run_file)
    path = animate(series, meta, out, fps=int(args.fps), frames=int(args.frames))
    n = min(int(args.frames), len(series["q"]))
    print(f"wrote {path} ({n} frames at {args.fps} fps)")
    return 0

def view_command(args: argparse.Namespace) -> int:
    """``rcmkit view RUN_FILE [RUN_FILE ...] [--html OUT] [--fps F] [--max-frames N] [--meshes M]``.

    With ``--html`` the page is written there; without, to a temporary file that the default
    browser opens (:mod:`webbrowser`); the path is printed either way.

    Raises:
        ViewError: bad run file or output path (exit code 2).
    """
    import tempfile
    import webbrowser

    from toolkit.apps.view import ViewError, write_page
    from toolkit.core.runfile import check_output_file

    if args.html is not None:
        if Path(args.html).suffix.lower() not in (".html", ".htm"):
            raise ViewError(f"--html must name an .html file, got '{args.html}'")
        check_output_file(args.html, "--html")
    out = Path(args.html) if args.html is not None else \
        Path(tempfile.mkdtemp(prefix="rcmkit-view-")) / "view.html"
    path = write_page(args.run_files, out, fps=float(args.fps), max_frames=int(args.max_frames),
                      meshes=args.meshes)
    print(f"wrote {path} ({len(args.run_files)} run{'s' if len(args.run_files) > 1 else ''})")
    if args.html is None and not webbrowser.open(path.resolve().as_uri()):
        print(f"rcmkit: no browser could be started; open {path} by hand", file=sys.stderr)
    return 0


def _output_failed(e: BaseException) -> bool:
    """Whether ``e`` is a write that the output's device refused (full, failing, read-only)."""
    import errno

    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG,
                                                  errno.EIO, errno.EROFS)


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush does not fail again."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rcmkit`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from toolkit.apps.interrupts import Terminated, fast_exit, install_sigterm

    install_sigterm()
    try:
        code = int(args.handler(args) or 0)
        sys.stdout.flush()  # a stdout that cannot take the output fails here, not at exit
        return code
    except RcmkitError as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"rcmkit: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        code = 143 if isinstance(e, Terminated) else 130
        print(f"rcmkit: {'terminated' if code == 143 else 'interrupted'}", file=sys.stderr)
        if argv is None:  # the console script: every with-block has cleaned up by now
            fast_exit(code)
        return code
    except BrokenPipeError:
        # The reader of stdout went away (``| head``): not an error of rcmkit. Point stdout at
        # /dev/null so the interpreter's final flush does not fail again, exit 141 quietly.
        _stdout_to_devnull()
        return 141

    except MemoryError:  # Python's carries no message: say what ran out
        print("rcmkit: error: out of memory (an input is too large for this machine)", file=sys.stderr)
        return 2
    except Exception as e:  # internal error: exit 1, traceback only with --debug
        if _output_failed(e):
            # a full or failing device (stdout on /dev/full, a full disk under --out): the
            # place given for the output cannot take it, as with an unwritable --out
            _stdout_to_devnull()
            assert isinstance(e, OSError)
            where = f" {e.filename}" if e.filename else ""
            print(f"rcmkit: error: cannot write the output{where}: {e.strerror}", file=sys.stderr)
            return 2
        if args.debug:
            raise
        print(f"rcmkit: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
