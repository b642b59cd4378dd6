"""Resumable sweeps: caching, interruption and resume, errors, stale files, Dask parity."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from toolkit.experiments.sweep import (
    SweepError,
    Task,
    demo_task,
    load_rows,
    run_sweep,
    task_seed,
    to_records,
)


def _tasks(n: int, sleep: float = 0.0) -> list[Task]:
    return [Task(f"seed={i}", {"seed": task_seed(f"seed={i}", 7), "n": 500, "sleep": sleep})
            for i in range(n)]


def test_task_seed_is_stable():
    assert task_seed("a", 0) == task_seed("a", 0)
    assert task_seed("a", 0) != task_seed("a", 1) != task_seed("b", 0)
    # Pinned value: sha256-based, independent of PYTHONHASHSEED and of the process.
    out = subprocess.run([sys.executable, "-c", "from toolkit.experiments.sweep import task_seed; "
                          "print(task_seed('a', 0))"], capture_output=True, text=True,
                         env={**os.environ, "PYTHONHASHSEED": "123"}, check=True)
    assert int(out.stdout) == task_seed("a", 0)


def test_tiny_sweep_runs_and_caches(tmp_path: Path):
    tasks = _tasks(5)
    rows = run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False,
                     required=("mean", "std"))
    assert [r.key for r in rows] == [t.key for t in tasks]
    assert all(r.ok and not r.cached for r in rows)
    assert sorted(p.stem for p in tmp_path.glob("*.json")) == sorted(t.key for t in tasks)
    again = run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert all(r.cached for r in again)
    assert [r.result for r in again] == [r.result for r in rows]
    assert isinstance(rows[0].result["first"], list)  # arrays stored as JSON lists
    rer = run_sweep(tasks[:2], demo_task, cache_dir=tmp_path, jobs=1, progress=False, rerun=True)
    assert not any(r.cached for r in rer)
    assert [r.result for r in rer] == [r.result for r in rows[:2]]  # same seed, same numbers
    recs = to_records(rows)
    assert recs[0]["key"] == "seed=0" and "mean" in recs[0] and "seed" in recs[0]
    assert [r.key for r in load_rows(tmp_path)] == sorted(t.key for t in tasks)


def test_local_processes_match_in_process(tmp_path: Path):
    tasks = _tasks(4)
    a = run_sweep(tasks, demo_task, cache_dir=tmp_path / "a", jobs=1, progress=False)
    b = run_sweep(tasks, demo_task, cache_dir=tmp_path / "b", jobs=2, progress=False)
    assert [r.result for r in a] == [r.result for r in b]
    assert [r.key for r in b] == [t.key for t in tasks]


class _Interrupt:
    """Task function that raises KeyboardInterrupt (like Ctrl-C) on its (k+1)-th call."""

    def __init__(self, k: int):
        self.k = k
        self.calls = 0

    def __call__(self, params: dict) -> dict:
        self.calls += 1
        if self.calls > self.k:
            raise KeyboardInterrupt
        return demo_task(params)


def test_interrupted_sweep_resumes_without_loss_or_duplicates(tmp_path: Path):
    tasks = _tasks(8)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(tasks, _Interrupt(3), cache_dir=tmp_path, jobs=1, progress=False)
    assert len(list(tmp_path.glob("*.json"))) == 3
    counting = _Interrupt(10**9)
    rows = run_sweep(tasks, counting, cache_dir=tmp_path, jobs=1, progress=False)
    assert counting.calls == 5  # only the missing ones
    assert [r.key for r in rows] == [t.key for t in tasks]
    assert sum(r.cached for r in rows) == 3
    fresh = run_sweep(tasks, demo_task, cache_dir=tmp_path / "fresh", jobs=1, progress=False)
    assert [r.result for r in rows] == [r.result for r in fresh]


def test_sigkill_mid_sweep_then_resume(tmp_path: Path):
    cache = tmp_path / "cache"
    script = textwrap.dedent(f"""
        from toolkit.experiments.sweep import Task, demo_task, run_sweep, task_seed
        tasks = [Task(f"seed={{i}}", {{"seed": task_seed(f"seed={{i}}", 7), "n": 500,
                                      "sleep": 0.25}}) for i in range(10)]
        run_sweep(tasks, demo_task, cache_dir={str(cache)!r}, jobs=1, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 60
        while len(list(cache.glob("*.json"))) < 3:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = sorted(p.stem for p in cache.glob("*.json"))
    assert 3 <= len(done) < 10
    for p in cache.glob("*.json"):  # every result file is complete JSON
        json.loads(p.read_text())
    tasks = _tasks(10, sleep=0.25)
    counting = _Interrupt(10**9)
    rows = run_sweep(tasks, counting, cache_dir=cache, jobs=1, progress=False)
    assert counting.calls == 10 - len(done)
    assert [r.key for r in rows] == [t.key for t in tasks]
    assert sorted(r.key for r in rows if r.cached) == done
    assert len(list(cache.glob("*.json"))) == 10
    ref = [demo_task(t.params) for t in tasks]
    assert [r.result["mean"] for r in rows] == [x["mean"] for x in ref]


def _fail_on_seed_two(params: dict) -> dict:
    if params["i"] == 2:
        raise RuntimeError("boom\nsecond line")
    return {"i": params["i"]}


def test_failing_task_is_a_row_not_a_crash(tmp_path: Path):
    tasks = [Task(f"i={i}", {"i": i}) for i in range(4)]
    rows = run_sweep(tasks, _fail_on_seed_two, cache_dir=tmp_path, jobs=1, progress=False)
    assert [r.status for r in rows] == ["ok", "ok", "error", "ok"]
    assert rows[2].error.startswith("RuntimeError: boom second line")
    assert "\n" not in rows[2].error
    assert not (tmp_path / "i=2.json").exists()  # errors are retried on resume
    nan_rows = run_sweep([Task("nan", {})], lambda p: {"x": float("nan")}, cache_dir=tmp_path,
                         jobs=1, progress=False)
    assert nan_rows[0].status == "error" and "not finite" in nan_rows[0].error
    missing = run_sweep([Task("m", {})], lambda p: {"x": 1.0}, cache_dir=tmp_path, jobs=1,
                        progress=False, required=("y",))
    assert missing[0].status == "error" and "y" in missing[0].error


def test_stale_and_corrupt_cache_files_are_recomputed(tmp_path: Path):
    tasks = _tasks(2)
    run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    (tmp_path / "seed=0.json").write_text('{"schema": "rcmkit.sweep/1", "key": ')  # truncated
    changed = [Task("seed=1", {**tasks[1].params, "n": 10}), tasks[0]]
    with pytest.warns(UserWarning):
        rows = run_sweep(changed, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert not any(r.cached for r in rows)
    rec = json.loads((tmp_path / "seed=1.json").read_text())
    assert rec["params"]["n"] == 10 and rec["schema"] == "rcmkit.sweep/1"


@pytest.mark.parametrize("tasks,match", [
    ([Task("a/b", {})], "safe file name"),
    ([Task("a", {}), Task("a", {})], "duplicate"),
    ([Task("a", {"x": float("nan")})], "finite JSON"),
    ([("a", {"x": object()})], "finite JSON"),
    (["a"], "a task must be"),
])
def test_bad_tasks(tmp_path: Path, tasks, match):
    with pytest.raises(SweepError, match=match):
        run_sweep(tasks, demo_task, cache_dir=tmp_path, progress=False)


def test_bad_scheduler_address(tmp_path: Path):
    pytest.importorskip("distributed")
    with pytest.raises(SweepError, match="tcp://host:port"):
        run_sweep(_tasks(1), demo_task, cache_dir=tmp_path, scheduler="localhost:8786",
                  progress=False)


def test_dask_local_cluster_matches_local(tmp_path: Path):
    distributed = pytest.importorskip("distributed")
    tasks = _tasks(4)
    local = run_sweep(tasks, demo_task, cache_dir=tmp_path / "local", jobs=1, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        rows = run_sweep(tasks, demo_task, cache_dir=tmp_path / "dask", progress=False,
                         scheduler=cluster.scheduler_address)
        assert all(r.ok and not r.cached for r in rows)
        again = run_sweep(tasks, demo_task, cache_dir=tmp_path / "dask", progress=False,
                          scheduler=cluster.scheduler_address)
        assert all(r.cached for r in again)
    assert [r.key for r in rows] == [t.key for t in tasks]
    assert [r.result for r in rows] == [r.result for r in local]


# ---------------------------------------------------------------------------- hostile caches
def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in state  # a zombie has exited


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_workers_die_with_their_parent(tmp_path: Path):
    """Regression: after the sweep's process was killed, its joblib workers kept running."""
    cache, pids = tmp_path / "cache", tmp_path / "pids"
    pids.mkdir()
    script = textwrap.dedent(f"""
        import os, time
        from pathlib import Path
        from toolkit.experiments.sweep import run_sweep
        def slow(params):
            Path({str(pids)!r}, str(os.getpid())).touch()
            time.sleep(30)
            return {{"i": params["i"]}}
        run_sweep([(f"i={{i}}", {{"i": i}}) for i in range(6)], slow, cache_dir={str(cache)!r},
                  jobs=2, progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 60
        while len(list(pids.iterdir())) < 2:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        workers = [int(p.name) for p in pids.iterdir()]
        assert all(_alive(w) for w in workers)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "workers outlived the sweep"
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in pids.iterdir():
            try:
                os.kill(int(p.name), signal.SIGKILL)
            except OSError:
                pass
    assert not list(cache.glob("*.json"))


def test_second_sweep_on_a_folder_is_refused(tmp_path: Path):
    from toolkit.experiments.sweep import cache_lock

    cache = tmp_path / "cache"
    cache.mkdir()
    with cache_lock(cache), pytest.raises(SweepError, match=rf"pid {os.getpid()}\) is using"):
        run_sweep(_tasks(2), demo_task, cache_dir=cache, jobs=1, progress=False)
    rows = run_sweep(_tasks(2), demo_task, cache_dir=cache, jobs=1, progress=False)  # released
    assert all(r.ok for r in rows)


def test_lock_held_by_another_process_exits_2(tmp_path: Path):
    cache = tmp_path / "cache"
    cache.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from pathlib import Path
        from toolkit.experiments.sweep import cache_lock
        with cache_lock(Path({str(cache)!r})):
            Path({str(cache)!r}, "held").touch()
            time.sleep(30)
    """)])
    try:
        deadline = time.monotonic() + 30
        while not (cache / "held").exists():
            assert holder.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        with pytest.raises(SweepError, match=f"pid {holder.pid}"):
            run_sweep(_tasks(1), demo_task, cache_dir=cache, jobs=1, progress=False)
    finally:
        holder.kill()
        holder.wait()


def test_stale_temporaries_are_cleaned(tmp_path: Path):
    cache = tmp_path / "cache"
    cache.mkdir()
    stale = cache / ".seed=0.json.abc123.tmp"
    stale.write_text("{half")
    rows = run_sweep(_tasks(1), demo_task, cache_dir=cache, jobs=1, progress=False)
    assert rows[0].ok and not stale.exists()
    assert not list(cache.glob(".*.tmp"))


def test_rows_record_the_computing_commit_and_older_files_still_load(tmp_path: Path):
    """Each cached row names the commit and date that computed it; a file without it loads."""
    from toolkit.core.provenance import git_commit
    from toolkit.experiments.study import row_groups, rows_provenance_text

    tasks = _tasks(3)
    rows = run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    commit = git_commit()
    rec = json.loads((tmp_path / "seed=0.json").read_text())
    assert rec["commit"] == commit and rec["finished"] == rows[0].finished
    again = run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert [r.commit for r in again] == [commit] * 3
    assert [r.finished for r in again] == [r.finished for r in rows]
    # An older cache file (no commit field) is still a valid row, of unknown commit.
    del rec["commit"]
    (tmp_path / "seed=0.json").write_text(json.dumps(rec))
    old = run_sweep(tasks, demo_task, cache_dir=tmp_path, jobs=1, progress=False)
    assert all(r.cached for r in old) and old[0].commit is None and old[1].commit == commit
    groups = row_groups(old)
    assert sorted((g["commit"] or "", g["rows"]) for g in groups) == sorted(
        [("", 1), (commit or "", 2)]) or commit is None
    text = rows_provenance_text(old)
    assert "unknown (older cache file" in text and rows[0].finished[:10] in text
