"""``rcmkit study NAME``: run one of the study programs in ``studies/``.

Each study is a thin, resumable program ``studies/<name>.py`` with ``main(argv) -> int``,
also runnable as a script (``python studies/paper.py``). The studies ship with the package
as ``toolkit.studies`` (the repository's top-level ``studies/``, mapped by ``package-dir``
in pyproject.toml). A study writes ``REPORT.md``, its figures and its results table into
``--out DIR``, by default ``reports/<name>/`` under the working directory, and caches its
rows in ``DIR/.cache`` (default ``.rcmkit_cache/studies/<name>/`` under the working
directory): never into the installed package or the source tree.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

from toolkit.core.exceptions import StudyError
from toolkit.core.resources import checkout_root, studies_dir

STUDIES = ("paper", "solvers", "optimality", "convergence", "robustness", "horizon", "pareto",
           "baselines", "frameworks", "scenarios")

#: rnn-jin-rcm's RCM weights (Table I's RNN row gives no h3, k2), as dotted problem keys:
#: the best setting of the ``baselines`` study's sensitivity sweep (its report is the
#: evidence); used by the ``paper``, ``optimality`` and ``pareto`` studies.
RNN_RCM_WEIGHTS: dict[str, float] = {"params.rnn.h3": 100.0, "params.rnn.k2": 5.0}


def jobs_arg(s: str) -> int:
    """Argparse type of ``--jobs``: -1 (all cores) or a positive integer (0 would make joblib raise)."""
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected -1 (all cores) or a positive integer, "
                                         f"got '{s}'") from None
    if v == 0 or v < -1:
        raise argparse.ArgumentTypeError(f"expected -1 (all cores) or a positive integer, got {v}")
    return v


def start_manipulability(problem_name: str) -> float:
    """mu(q0) of a shipped problem (or file): the null-space gain's matching point."""
    from toolkit.model.kinematics import Kinematics
    from toolkit.problem import load_problem

    pr = load_problem(problem_name)
    out = Kinematics(pr.robot).fused("tangent")(q=pr.q0, r_rcm=[0.0, 0.0, 0.0])
    return float(out["mu"])


def matched_nullspace_k0(problem_name: str, ratio: float | None = None) -> float:
    """``nullspace``'s k0 at T3 gain ``ratio`` (DESIGN §2.9): ``k0 = ratio / mu(q0)``.

    The null-space term ``N12 k0 grad mu = k0 mu N grad log mu`` is the QP's
    ``(h0/h1) N grad log mu`` with the state-dependent gain ``k0 mu``, matched at the start
    configuration (mu varies by a few per cent along the shipped paths). ``ratio`` None:
    the problem's own QP weights, h0/h1 (Table I's VPRNN row: 0.01).
    """
    from toolkit.problem import load_problem

    if ratio is None:
        w = load_problem(problem_name).qp_params
        ratio = float(w.h0) / float(w.h1)
    return float(ratio) / start_manipulability(problem_name)


def load_study(name: str) -> ModuleType:
    """Import the study ``name`` (``toolkit.studies.<name>``) as a module.

    From a source checkout (:func:`toolkit.core.resources.checkout_root`) the checkout's own
    ``studies/<name>.py`` is loaded.

    Raises:
        StudyError: unknown study name, or the studies are not installed.
    """
    if name not in STUDIES:
        import difflib

        close = difflib.get_close_matches(name, STUDIES, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise StudyError(f"unknown study '{name}'{hint}; available: {', '.join(STUDIES)}")
    modname = f"toolkit.studies.{name}"
    if checkout_root() is None:
        try:
            return importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name not in ("toolkit.studies", modname):
                raise  # the study itself imports something that is missing
    # A source checkout runs its own study file (an editable install of another checkout
    # would otherwise serve that one's toolkit.studies).
    path = studies_dir() / f"{name}.py"
    if not path.is_file():
        raise StudyError(f"study '{name}' is not installed (no module {modname}); "
                         "reinstall rcmkit: pip install rcmkit")
    spec = importlib.util.spec_from_file_location(f"rcmkit_study_{name}", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def study_argv(args: argparse.Namespace) -> list[str]:
    """The argument list a study's ``main`` takes, from ``rcmkit study``'s arguments."""
    argv: list[str] = []
    if args.rerun:
        argv.append("--rerun")
    if args.quick:
        argv.append("--quick")
    if args.out:
        argv += ["--out", args.out]
    if args.jobs is not None:
        argv += ["--jobs", str(args.jobs)]
    if args.scheduler:
        argv += ["--scheduler", args.scheduler]
    if getattr(args, "methods", None):
        argv += ["--methods", args.methods]
    if getattr(args, "regime", None):
        argv += ["--regime", args.regime]
    return argv


# ---------------------------------------------------------------------------- shared study code
def reports_dir() -> Path:
    """Default parent of the report folders: ``reports/`` under the working directory."""
    return Path.cwd() / "reports"


def cache_root() -> Path:
    """Default parent of the study caches: ``.rcmkit_cache/studies/`` under the working directory."""
    return Path.cwd() / ".rcmkit_cache" / "studies"


def study_parser(name: str, description: str) -> argparse.ArgumentParser:
    """The common command line of every study program."""
    p = argparse.ArgumentParser(prog=f"rcmkit study {name}", description=description)
    p.add_argument("--rerun", action="store_true", help="recompute finished rows")
    p.add_argument("--quick", action="store_true", help="tiny sizes (tests, smoke runs)")
    p.add_argument("--out", help=f"report folder, its cache in OUT/.cache (default ./reports/{name}, "
                                 f"cache ./.rcmkit_cache/studies/{name})")

    p.add_argument("--jobs", type=jobs_arg, default=-1, help="local processes (joblib; -1: all cores)")
    p.add_argument("--scheduler", help="Dask scheduler address tcp://host:port")
    p.add_argument("--methods", type=method_list, default=[], metavar="A,B",
                   help="extra methods (see `rcmkit list`; plugins included) run beside the "
                        "study's own, in the same tables and figures")
    p.add_argument("--regime", choices=["kinematic", "dynamic"],
                   help="regime of the study's runs (run_task param 'regime'; default: the study's)")
    return p


def method_list(text: str) -> list[str]:
    """``"a, b,c"`` -> ``["a", "b", "c"]`` (empty items dropped, order kept, no repeats)."""
    return list(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))


def extra_methods(args: argparse.Namespace, base: list[str]) -> list[str]:
    """The ``--methods`` names that are not already in the study's list ``base``, checked.

    A study appends them to its own methods: they run on the same problems and appear in
    the same tables and figures (a study's claims stay about its own methods). Worker
    processes find plugin methods through the installed entry points; a method registered
    at run time with :func:`toolkit.register_method` is seen by ``--jobs 1`` runs only.

    Raises:
        StudyError: a name that is not an available method (one line, with the valid names).
    """
    from toolkit.methods.registry import REGISTRY

    names = list(getattr(args, "methods", None) or [])
    avail = REGISTRY.names()
    for m in names:
        if m not in avail:
            broken = [p for p in REGISTRY.failures([m]) if p.blocks]
            why = broken[0].line() if broken else f"available: {', '.join(avail)}"
            raise StudyError(f"--methods: unknown method '{m}'; {why}")
    return [m for m in names if m not in base]


def study_dirs(name: str, args: argparse.Namespace) -> tuple[Path, Path]:
    """(report folder, cache folder) of a study, both created; quick runs get their own cache.

    With ``--out DIR``: ``DIR`` and ``DIR/.cache``. Without: ``./reports/<name>`` and
    ``./.rcmkit_cache/studies/<name>[-quick]`` under the working directory.

    Raises:
        StudyError: a folder cannot be created (a file is in the way, no permission).
    """
    if args.out:
        out = Path(args.out)
        cache = out / ".cache"
    else:
        out = reports_dir() / name
        cache = cache_root() / (f"{name}-quick" if args.quick else name)
    for d in (out, cache):
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StudyError(f"cannot create the folder {d} ({e.strerror or e}); "
                             "give a writable --out DIR") from None
    return out, cache


def drop_stale_rows(tasks: list, cache: Path) -> None:  # noqa: ANN001 - (key, params) pairs
    """Delete cached rows whose time series file (``params['series_path']``) is gone.

    Such a row is recomputed by the sweep: the figures need its series.
    """
    for key, params in tasks:
        sp = params.get("series_path")
        stale = cache / f"{key}.json"
        if sp and not Path(sp).is_file() and stale.exists():
            stale.unlink()


def settle_time(t, err, threshold: float) -> float | None:  # noqa: ANN001 - arrays
    """First time after which ``err`` stays <= ``threshold`` (None if it never settles)."""
    import numpy as np

    err = np.asarray(err)
    above = np.nonzero(err > threshold)[0]
    if above.size == 0:
        return float(t[0])
    last = int(above[-1])
    if last + 1 >= len(t):
        return None
    return float(t[last + 1])


def _merge(base: dict, changes: dict) -> dict:
    """Nested dict merge (``changes`` wins), without mutating ``base``."""
    out = dict(base)
    for k, v in changes.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_task(params: dict) -> dict:
    """One closed-loop run for a sweep: load, adjust, run, save the series, summarise.

    Params: ``problem`` (name or path), ``overrides`` (dotted TOML keys and values applied to
    the file before validation, :func:`toolkit.problem.load_problem`: e.g.
    ``{"params.qp.h0": 0.0}``), ``method``, optional ``duration`` [s], ``rcm_form``,
    ``options`` (method options), ``problem_changes`` (``Problem.with_`` keyword arguments:
    lists become arrays), ``series_path`` (where to save the time series; optional),
    ``settle_threshold`` [m] (default 1e-4), ``toml_changes`` (nested changes to the problem
    file's dict, re-validated: e.g. ``{"perturbation": {"seed": 3}}``), ``record`` (names of
    per-tick ``TickSolution.extras`` scalars to store in the series as ``extra_<name>``),
    ``regime`` (``kinematic`` or ``dynamic``; default the problem's), ``dynamics``
    (``DynamicsSettings.with_`` changes, e.g. ``{"disturbances": {"sensor_noise": 1e-4}}``).

    Returns:
        The run summary plus ``settle_time_tracking_s``, ``settle_time_rcm_s`` (None when
        the error never settles below the threshold) and ``wall_s``.
    """
    import time

    import numpy as np

    from toolkit.problem import load_problem
    from toolkit.sim.loop import run

    t0 = time.perf_counter()
    problem = load_problem(params["problem"], params.get("overrides"))
    changes = dict(params.get("problem_changes") or {})
    for k, v in list(changes.items()):
        if isinstance(v, list):
            changes[k] = np.asarray(v, dtype=float)
    if params.get("duration"):
        changes["duration"] = float(params["duration"])
    if params.get("rcm_form"):
        changes["rcm_form"] = params["rcm_form"]
    if params.get("toml_changes"):
        from toolkit.problem import problem_from_dict

        raw = _merge(problem.source, params["toml_changes"])
        problem = problem_from_dict(raw, path=problem.path)
    if params.get("regime") or params.get("dynamics"):
        dyn = dict(params.get("dynamics") or {})
        if params.get("regime"):
            dyn["regime"] = params["regime"]
        changes["dynamics"] = problem.dynamics.with_(**dyn)
    if changes:
        problem = problem.with_(**changes)
    record = list(params.get("record") or [])
    recorded: dict[str, list[float]] = {k: [] for k in record}

    def on_tick(k: int, sol) -> None:  # noqa: ANN001 - TickSolution
        for name in record:
            v = sol.extras.get(name)
            recorded[name].append(float(v) if isinstance(v, (int, float)) else float("nan"))

    res = run(problem, params["method"], on_tick=on_tick if record else None,
              **(params.get("options") or {}))
    for name, vals in recorded.items():
        res.series[f"extra_{name}"] = np.asarray(vals)
    if params.get("series_path"):
        res.save(params["series_path"])
    s = dict(res.summary)
    thr = float(params.get("settle_threshold", 1e-4))
    s["settle_time_tracking_s"] = settle_time(res.series["t"], res.series["tracking_error"], thr)
    s["settle_time_rcm_s"] = settle_time(res.series["t"], res.series["rcm_error"], thr)
    s["wall_s"] = time.perf_counter() - t0
    # JSON-safe: drop non-finite floats (the sweep rejects them) but say so.
    for k, v in list(s.items()):
        if isinstance(v, float) and not np.isfinite(v):
            s[k] = None
            s.setdefault("nonfinite_fields", []).append(k)
    return s


def reference_task(params: dict) -> dict:
    """The offline NLP reference of a problem for a sweep (saved as a series file).

    Params: ``problem``, ``overrides`` (as :func:`run_task`), optional ``duration``,
    ``grid_dt`` (default 0.01 s), ``objective``
    (``mu``), ``kind`` (``trajectory`` or ``pointwise``), ``starts``, ``seed``,
    ``series_path``.

    Returns:
        The reference summary (IPOPT status, iterations, timings, mu figures) and ``wall_s``.
    """
    import time

    import toolkit.reference as nlp
    from toolkit.problem import load_problem

    t0 = time.perf_counter()
    problem = load_problem(params["problem"], params.get("overrides"))
    if params.get("duration"):
        problem = problem.with_(duration=float(params["duration"]))
    grid = float(params.get("grid_dt", nlp.DEFAULT_GRID_DT))
    obj = params.get("objective", "mu")
    if params.get("kind", "trajectory") == "pointwise":
        res = nlp.pointwise_reference(problem, grid, obj, starts=int(params.get("starts", 3)),
                                      seed=int(params.get("seed", 0)))
    else:
        res = nlp.trajectory_reference(problem, grid, obj)
    if params.get("series_path"):
        nlp.save_reference(params["series_path"], problem, res)
    s = res.summary()
    s["wall_s"] = time.perf_counter() - t0
    return s


def sweep_task(params: dict) -> dict:
    """Dispatch a sweep task by ``params['task']``: ``run`` (default) or ``reference``."""
    if params.get("task") == "reference":
        return reference_task(params)
    return run_task(params)


def timing_text(rows: list, elapsed: float) -> str:  # noqa: ANN001 - SweepRow list
    """The Timing section of a report: this invocation's wall time and the rows' compute time.

    Cached rows keep the wall time they took when they were computed, so the total compute
    time of the study is stated even when the report is regenerated from the cache.
    """
    cached = sum(1 for r in rows if getattr(r, "cached", False))
    compute = sum(float(getattr(r, "elapsed_s", 0.0) or 0.0) for r in rows)
    return (f"This invocation: {elapsed:.1f} s wall on this machine ({len(rows) - cached} rows "
            f"computed, {cached} reused from the cache; `--rerun` recomputes them all). "
            f"Compute time of all {len(rows)} rows when they were computed: {compute:.1f} s "
            f"(sum over tasks; with 2 local processes the fresh study takes about half of it, "
            f"plus figures).\n\n" + rows_provenance_text(rows))


def row_groups(rows: list) -> list[dict]:  # noqa: ANN001 - SweepRow list
    """The rows grouped by the commit that computed them, with their dates.

    Returns:
        One dict per commit (``None``: rows whose cache file predates the commit field, or
        computed outside a checkout): ``commit``, ``rows`` (count), ``first``/``last``
        (earliest and latest ``finished`` date), ``keys`` (the row keys, sorted), in order
        of the first date.
    """
    groups: dict[str | None, dict] = {}
    for r in rows:
        if not getattr(r, "ok", True):
            continue
        c = getattr(r, "commit", None)
        g = groups.setdefault(c, {"commit": c, "rows": 0, "first": None, "last": None, "keys": []})
        g["rows"] += 1
        g["keys"].append(r.key)
        f = getattr(r, "finished", None)
        if f:
            g["first"] = f if g["first"] is None else min(g["first"], f)
            g["last"] = f if g["last"] is None else max(g["last"], f)
    for g in groups.values():
        g["keys"].sort()
    return sorted(groups.values(), key=lambda g: g["first"] or "")


def rows_provenance_text(rows: list) -> str:  # noqa: ANN001 - SweepRow list
    """Which commit computed which rows, and when: one line per row group."""
    lines = ["Row provenance (the code commit that computed each group of rows, and when):"]
    for g in row_groups(rows):
        commit = g["commit"] or "unknown (older cache file or no checkout)"
        when = (g["first"] if g["first"] == g["last"] else f"{g['first']} .. {g['last']}") or "?"
        keys = ", ".join(g["keys"][:4]) + (f", ... ({g['rows']} rows)" if g["rows"] > 4 else "")
        lines.append(f"- `{commit}`: {g['rows']} rows, computed {when} ({keys})")
    return "\n".join(lines)


def finish_study(out: Path, name: str, title: str, sections: list[tuple[str, str]], rows: list,
                 elapsed: float, what: str = "runs", **report: Any) -> int:
    """The end of every study's ``main``: timing section, report with provenance, one line.

    Appends the "Timing" section (:func:`timing_text`), writes ``out/REPORT.md`` with the
    ``report`` keywords of :func:`toolkit.experiments.report.write_report` (tables, figures,
    params) and the provenance of this run, prints where it went, and returns the exit code:
    0 when every row ran, 1 otherwise.
    """
    from toolkit.core.provenance import provenance
    from toolkit.experiments.report import write_report

    write_report(out, title, [*sections, ("Timing", timing_text(rows, elapsed))],
                 prov=provenance(elapsed_s=round(elapsed, 1)), **report)
    print(f"{name} study: {len(rows)} {what}, report {out / 'REPORT.md'} ({elapsed:.1f} s)")
    return 0 if all(r.ok for r in rows) else 1
