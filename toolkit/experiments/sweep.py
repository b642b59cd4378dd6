"""Resumable parallel sweeps: independent tasks through joblib or a Dask cluster, cached.

A sweep is a list of :class:`Task` (a stable string ``key`` and JSON-serialisable
``params``) and a function ``fn(params) -> dict``. :func:`run_sweep` runs the tasks whose
results are not cached yet and writes each finished result, as soon as it arrives, to
``cache_dir/<key>.json`` with an atomic rename (:func:`toolkit.sim.loop.atomic_write_bytes`):
killing a sweep (SIGINT or SIGKILL) loses only the tasks in flight and never leaves a
half-written result file; running it again computes only what is missing.

Where the tasks run:

* ``jobs == 1``: in this process, one after the other;
* otherwise local processes through joblib's ``loky`` backend (``jobs = -1``: one per core);
* ``scheduler = "tcp://host:port"``: on that Dask cluster (``distributed.Client`` +
  ``client.map``); the results come back to this process, which writes the cache, so the
  workers need no shared file system. Needs the ``dist`` extra (``pip install rcmkit[dist]``).

Every cache file has a fixed schema (checked on load): ``schema`` (:data:`SCHEMA`), ``key``,
``params``, ``params_sha`` (a file whose params no longer match its task is stale and
recomputed), ``result``, ``elapsed_s``, ``finished`` (date), ``commit`` (the git commit of
the code that computed it; optional, older files lack it), ``artefacts`` (size and SHA-256
of the time series file the task wrote, ``params["series_path"]``: a row whose file is
missing, truncated or changed is recomputed; older rows get the archive's CRC check), and
the result keys the caller requires (``required=``) (:mod:`toolkit.experiments.sweep_files`).
A task that raises, or returns a non-finite number, gets status ``error`` with a one-line
message; its row is returned but not cached, so a rerun retries it.
Same task params -> same numbers: results are stored as exact JSON (float repr round-trips)
and fresh results go through the same round trip, so cached and fresh rows are identical.
Seeds for a task come from :func:`task_seed` (stable across processes, unlike ``hash``).

Interrupted and concurrent work: a sweep holds an exclusive lock on ``cache_dir/.lock``
(``fcntl.flock``) while it runs, so a second sweep on the same folder stops at once with a
:class:`SweepError` naming the holder's pid (the CLI exits 2); with the lock held, the
temporary files of atomic writes that an earlier, killed sweep left behind are removed.
Local worker processes watch their parent and exit as soon as it is gone, so a killed
sweep leaves no worker running (loky would otherwise keep them busy with queued tasks).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import re
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import SweepError
from toolkit.core.runfile import atomic_write_bytes
from toolkit.experiments.sweep_files import _artefact_problem, _artefacts, cache_lock

SCHEMA = "rcmkit.sweep/1"
_KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+,-]{0,200}$")



@dataclass(frozen=True)
class Task:
    """One independent unit of a sweep.

    Attributes:
        key: stable identifier, also the cache file name (letters, digits, ``._=+,-``).
        params: JSON-serialisable arguments passed to the sweep function.
    """

    key: str
    params: dict = field(default_factory=dict)


@dataclass
class SweepRow:
    """The outcome of one task.

    Attributes:
        key: the task key.
        params: the task params (after a JSON round trip).
        result: what the function returned (JSON round trip), None on error.
        status: ``ok``; ``failed`` when the task ran and its result says the method failed
            (``method_failed``, :mod:`toolkit.methods.outcome`: the figures exist and are
            cached, tables show the run as failed); ``error`` when the task raised.
        error: one-line error message (None when ok).
        elapsed_s: wall time of the task [s] (when it was computed).
        cached: True when read from the cache rather than computed in this call.
        commit: the git commit of the code that computed the row
            (:func:`toolkit.core.provenance.git_commit`; None when unknown or from an older cache
            file that did not record it).
        finished: when the row was computed (ISO 8601; None when unknown).
    """

    key: str
    params: dict
    result: dict | None
    status: str = "ok"
    error: str | None = None
    elapsed_s: float = 0.0
    cached: bool = False
    commit: str | None = None
    finished: str | None = None

    def __post_init__(self) -> None:
        if self.status == "ok" and isinstance(self.result, dict) \
                and self.result.get("method_failed") is True:
            self.status = "failed"

    @property
    def ok(self) -> bool:
        """Whether the task produced its result (``ok``, or ``failed``: its method failed)."""
        return self.status in ("ok", "failed")


# ---------------------------------------------------------------------------- helpers
def task_seed(key: str, base_seed: int = 0) -> int:
    """A seed derived from a task key and a base seed, identical in every process [0, 2**31)."""
    h = hashlib.sha256(f"{base_seed}:{key}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"value of type {type(o).__name__} is not JSON-serialisable")


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=_jsonable, allow_nan=False, sort_keys=True)


def _roundtrip(obj: Any) -> Any:
    return json.loads(_dumps(obj))


def _params_sha(params: dict) -> str:
    return hashlib.sha256(_dumps(params).encode()).hexdigest()[:16]


def _nonfinite_path(obj: Any, prefix: str = "") -> str | None:
    """Dotted path of the first NaN/inf inside ``obj`` (None if all finite)."""
    if isinstance(obj, (float, np.floating)):
        return None if math.isfinite(float(obj)) else (prefix or "<value>")
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.all(np.isfinite(obj)):
            return prefix or "<array>"
        return None
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            p = _nonfinite_path(v, f"{prefix}.{k}" if prefix else str(k))
            if p:
                return p
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            p = _nonfinite_path(v, f"{prefix}[{i}]")
            if p:
                return p
    return None


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split())
    return f"{type(e).__name__}: {msg}"[:500]


def as_tasks(tasks: Iterable[Task | tuple[str, dict] | Mapping[str, Any]]) -> list[Task]:
    """Normalise tasks given as :class:`Task`, ``(key, params)`` or ``{"key": .., "params": ..}``.

    Raises:
        SweepError: a key is not a safe file name, is duplicated, or params are not JSON.
    """
    out: list[Task] = []
    seen: set[str] = set()
    for t in tasks:
        if isinstance(t, Task):
            task = t
        elif isinstance(t, tuple) and len(t) == 2:
            task = Task(str(t[0]), dict(t[1]))
        elif isinstance(t, Mapping) and "key" in t:
            task = Task(str(t["key"]), dict(t.get("params", {})))
        else:
            raise SweepError("a task must be a Task, (key, params) or a dict with key; "
                             f"got {t!r:.80}")
        if not _KEY_RE.match(task.key):
            raise SweepError(f"task key '{task.key[:80]}' is not a safe file name "
                             "(letters, digits and ._=+,- only, at most 201 characters)")
        if task.key in seen:
            raise SweepError(f"duplicate task key '{task.key}'")
        seen.add(task.key)
        try:
            _dumps(task.params)
        except (TypeError, ValueError) as e:
            raise SweepError(f"task '{task.key}': params are not finite JSON ({e})") from None
        out.append(task)
    return out


# ---------------------------------------------------------------------------- cache
def cache_path(cache_dir: str | Path, key: str) -> Path:
    """The cache file of a task."""
    return Path(cache_dir) / f"{key}.json"


def _check_record(rec: Any, task: Task | None, required: Sequence[str]) -> str | None:
    """Why a cache record is unusable (None if it is fine)."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    for k in ("schema", "key", "params", "params_sha", "result", "elapsed_s", "finished"):
        if k not in rec:
            return f"missing field '{k}'"
    if rec["schema"] != SCHEMA:
        return f"schema {rec['schema']!r}, expected {SCHEMA!r}"
    if not isinstance(rec["result"], dict):
        return "result is not an object"
    if task is not None:
        if rec["key"] != task.key:
            return f"key {rec['key']!r} does not match the file"
        if rec["params_sha"] != _params_sha(task.params):
            return "params changed since it was computed"
    missing = [k for k in required if k not in rec["result"]]
    if missing:
        return f"result lacks {', '.join(missing)}"
    return None


def read_cached(cache_dir: str | Path, task: Task, required: Sequence[str] = ()) -> SweepRow | None:
    """The cached row of ``task``, or None when absent, unreadable or stale (with a warning).

    Stale includes a row whose time series file (:data:`ARTEFACT_PARAMS`) is missing,
    truncated or changed since the row was written: the task is run again.
    """
    p = cache_path(cache_dir, task.key)
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        warnings.warn(f"{p}: unreadable cache file ({_one_line(e)}); recomputing", stacklevel=2)
        return None
    why = _check_record(rec, task, required) or _artefact_problem(rec)
    if why is not None:
        warnings.warn(f"{p}: {why}; recomputing", stacklevel=2)
        return None
    return _cached_row(rec)


def _cached_row(rec: dict) -> SweepRow:
    """A row from a valid cache record (``commit`` is optional: older files lack it)."""
    commit = rec.get("commit")
    return SweepRow(key=rec["key"], params=rec["params"], result=rec["result"],
                    elapsed_s=float(rec["elapsed_s"]), cached=True,
                    commit=commit if isinstance(commit, str) else None,
                    finished=str(rec["finished"]))


def load_rows(cache_dir: str | Path, required: Sequence[str] = ()) -> list[SweepRow]:
    """Every valid cached row in ``cache_dir``, sorted by key (for regenerating reports)."""
    rows = []
    for p in sorted(Path(cache_dir).glob("*.json")):
        try:
            rec = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            continue
        if _check_record(rec, None, required) is None and rec["key"] == p.stem \
                and _artefact_problem(rec) is None:
            rows.append(_cached_row(rec))
    return rows


def _write(cache_dir: Path, row: SweepRow) -> None:
    rec = {
        "schema": SCHEMA,
        "key": row.key,
        "params": row.params,
        "params_sha": _params_sha(row.params),
        "result": row.result,
        "elapsed_s": row.elapsed_s,
        "finished": row.finished or time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "commit": row.commit,
        "artefacts": _artefacts(row.params),
    }
    data = (json.dumps(rec, allow_nan=False, sort_keys=True, indent=1) + "\n").encode()
    path = cache_path(cache_dir, row.key)
    atomic_write_bytes(path, lambda f: f.write(data))
    try:  # mkstemp creates 0600 files; results are meant to be shared and committed
        os.chmod(path, 0o644)
    except OSError:
        pass


# ---------------------------------------------------------------------------- execution
_WATCHING: list[int] = []  # the parent pid this worker process watches (set once)
WATCH_PERIOD_S = 0.5


def _watch_parent(parent_pid: int) -> None:
    """In a worker process: exit at once when the sweep's process ``parent_pid`` is gone.

    A process whose parent dies is re-parented, so ``os.getppid()`` changes; checked every
    :data:`WATCH_PERIOD_S` by a daemon thread, started once per worker process.
    """
    if os.getpid() == parent_pid or _WATCHING:
        return
    _WATCHING.append(parent_pid)

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(WATCH_PERIOD_S)

    threading.Thread(target=watch, name="rcmkit-parent-watch", daemon=True).start()


def _run_task(fn: Callable[[dict], Mapping[str, Any]], key: str, params: dict,
              required: tuple[str, ...], parent_pid: int | None = None
              ) -> tuple[str, str, Any, str | None, float]:
    """Run one task in a worker: (key, status, result, error, elapsed). Never raises Exception."""
    if parent_pid is not None:
        _watch_parent(parent_pid)
    t0 = time.perf_counter()
    try:
        res = fn(params)
        if not isinstance(res, Mapping):
            raise TypeError(f"the sweep function must return a dict, got {type(res).__name__}")
        bad = _nonfinite_path(res)
        if bad is not None:
            raise ValueError(f"result field '{bad}' is not finite (NaN or inf)")
        res = _roundtrip(dict(res))
        missing = [k for k in required if k not in res]
        if missing:
            raise KeyError(f"result lacks required field(s) {', '.join(missing)}")
        return key, "ok", res, None, time.perf_counter() - t0
    except Exception as e:  # a failing task is a row with a status, never a crash of the sweep
        tb = traceback.extract_tb(e.__traceback__)
        where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        return key, "error", None, _one_line(e) + where, time.perf_counter() - t0


def _local_results(call: Callable, todo: list[Task], jobs: int) -> Iterable[tuple]:
    if jobs == 1 or len(todo) == 1:
        for t in todo:
            yield call(t.key, t.params)
        return
    from joblib import Parallel, delayed

    par = Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")
    yield from par(delayed(call)(t.key, t.params) for t in todo)


def _dask_results(call: Callable, todo: list[Task], scheduler: str) -> Iterable[tuple]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SweepError("a Dask scheduler needs the dist extra: "
                         "pip install 'rcmkit[dist]'") from None
    if not re.match(r"^(tcp|tls|inproc|ws|wss)://", scheduler):
        raise SweepError(f"scheduler must be an address like tcp://host:port, got '{scheduler}'")
    try:
        client = Client(scheduler, timeout="15s")
    except (OSError, TimeoutError, ValueError) as e:
        raise SweepError(f"cannot connect to the Dask scheduler {scheduler}: "
                         f"{_one_line(e)}") from None
    try:
        futures = client.map(call, [t.key for t in todo], [t.params for t in todo], pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()


def run_sweep(
    tasks: Iterable[Task | tuple[str, dict] | Mapping[str, Any]],
    fn: Callable[[dict], Mapping[str, Any]],
    *,
    cache_dir: str | Path,
    jobs: int = -1,
    scheduler: str | None = None,
    rerun: bool = False,
    progress: bool = True,
    required: Sequence[str] = (),
    desc: str = "sweep",
) -> list[SweepRow]:
    """Run every task not cached yet, caching each result as soon as it finishes.

    Args:
        tasks: the tasks (:class:`Task`, ``(key, params)`` or ``{"key", "params"}``).
        fn: ``fn(params) -> dict`` of JSON-serialisable finite values; must be picklable
            (a module-level function) for local processes and Dask.
        cache_dir: folder of the ``<key>.json`` result files (created).
        jobs: local processes (joblib loky); 1 runs in this process; -1 one per core.
        scheduler: Dask scheduler address ``tcp://host:port``; overrides ``jobs``.
        rerun: recompute every task even when cached.
        progress: show a tqdm progress bar on stderr.
        required: result keys every row must have (checked on compute and on load).
        desc: progress bar label.

    Returns:
        One :class:`SweepRow` per task, in task order (cached rows have ``cached=True``).

    Raises:
        SweepError: bad task keys, the Dask scheduler cannot be reached, or another sweep
            is running on ``cache_dir``.
    """
    task_list = as_tasks(tasks)
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    with cache_lock(cache):
        return _run_locked(task_list, fn, cache, jobs, scheduler, rerun, progress,
                           tuple(required), desc)


def _run_locked(task_list: list[Task], fn: Callable[[dict], Mapping[str, Any]], cache: Path,
                jobs: int, scheduler: str | None, rerun: bool, progress: bool,
                required: tuple[str, ...], desc: str) -> list[SweepRow]:
    req = tuple(required)
    rows: dict[str, SweepRow] = {}
    todo: list[Task] = []
    for t in task_list:
        row = None if rerun else read_cached(cache, t, req)
        if row is None:
            todo.append(t)
        else:
            rows[t.key] = row
    by_key = {t.key: t for t in todo}
    commit = None
    if todo:
        from toolkit.core.provenance import git_commit

        commit = git_commit()
    bar = None
    if progress and task_list:
        from tqdm import tqdm

        bar = tqdm(total=len(task_list), initial=len(rows), desc=desc, unit="task",
                   file=sys.stderr, mininterval=0.5, dynamic_ncols=True)
    call = functools.partial(_run_task, fn, required=req,
                             parent_pid=None if scheduler else os.getpid())
    try:
        if todo:
            results = (_dask_results(call, todo, scheduler) if scheduler
                       else _local_results(call, todo, jobs))
            for key, status, res, err, elapsed in results:
                t = by_key[key]
                row = SweepRow(key=key, params=_roundtrip(t.params), result=res, status=status,
                               error=err, elapsed_s=elapsed, commit=commit,
                               finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
                if row.ok:
                    _write(cache, row)
                rows[key] = row
                if bar is not None:
                    bar.update(1)
                    if not row.ok:
                        bar.write(f"{desc}: task {key} failed: {err}")
                    elif row.status == "failed":
                        bar.write(f"{desc}: task {key}: {(res or {}).get('failure')}")
    finally:
        if bar is not None:
            bar.close()
    return [rows[t.key] for t in task_list]


def to_records(rows: Iterable[SweepRow], params: bool = True) -> list[dict]:
    """Flat dicts for tables: ``key``, ``status``, the params (if ``params``) and the result."""
    out = []
    for r in rows:
        rec: dict[str, Any] = {"key": r.key, "status": r.status}
        if params:
            rec.update(r.params)
        if r.result:
            rec.update(r.result)
        if r.error:
            rec["error"] = r.error
        out.append(rec)
    return out


def demo_task(params: dict) -> dict:
    """A tiny deterministic task (for tests and examples): statistics of seeded normals.

    Params: ``seed`` (int), ``n`` (samples, default 1000), ``sleep`` (seconds, default 0).
    """
    if params.get("sleep"):
        time.sleep(float(params["sleep"]))
    rng = np.random.default_rng(int(params["seed"]))
    x = rng.normal(size=int(params.get("n", 1000)))
    return {"mean": float(x.mean()), "std": float(x.std()), "p90": float(np.percentile(x, 90)),
            "first": x[:3]}
