"""Benchmarks 4 and 5: parallel jobs, and the store's share of a smoke run.

4. ``ncactl.protocol.run_jobs`` on a smoke protocol (table3 at scale smoke, seeds x variants
   jobs) with workers=2 against workers=1, each repetition into a fresh temporary results
   directory (nothing cached), repetitions interleaved.
5. During the workers=1 repetitions, ``Store.commit_run`` and ``Store.commit_pretrain`` (the
   Parquet/JSON writing) are timed through a wrapper; their share of the run's wall time is the
   store overhead. The MLflow mirror (``store.mirror_to_mlflow``) is timed separately into a
   fresh SQLite store: first with one run (import, database creation and migrations: the fixed
   cost), then the protocol's runs on top (the per-run cost).
"""

from __future__ import annotations

import contextlib
import statistics
import tempfile
import time
import warnings
from pathlib import Path

from benchmarks.harness import WALL, LoadMonitor, Result, interleaved
from ncactl import protocol
from ncactl.specs import Experiments
from ncactl.store import Store, git_commit, mirror_to_mlflow, package_versions


@contextlib.contextmanager
def timed_store(spent: list[float]):
    """Add the seconds spent in Store.commit_run / commit_pretrain to ``spent`` while active."""
    originals = Store.commit_run, Store.commit_pretrain

    def wrap(method):
        def timed(self, *args, **kwargs):
            started = time.perf_counter()
            try:
                return method(self, *args, **kwargs)
            finally:
                spent.append(time.perf_counter() - started)
        return timed

    Store.commit_run, Store.commit_pretrain = wrap(originals[0]), wrap(originals[1])
    try:
        yield
    finally:
        Store.commit_run, Store.commit_pretrain = originals


def run(experiments: Experiments, scratch: Path, *, experiment: str = "table3", seeds: int = 4,
        reps: int = 3) -> tuple[list[Result], dict]:
    jobs = protocol.expand(experiments, [experiment], scale="smoke", seeds=seeds)
    counter = iter(range(10_000))
    store_share: list[tuple[float, float]] = []  # (seconds in the store, wall) per workers=1 rep
    stores: dict[str, Path] = {}
    outcomes: dict[str, list[str]] = {}
    job_walls: dict[str, list[float]] = {}
    commits: list[int] = []

    def fresh(tag: str) -> Store:
        root = scratch / f"{tag}-{next(counter)}"
        stores[tag] = root
        return Store(root)

    # warm-up outside the timing: the first job of a process pays imports and first-call costs;
    # its store also gives the MLflow mirror its one-run fixed-cost measurement below
    warm_jobs = protocol.expand(experiments, ["table1"], scale="smoke", seed=0, variants=["old"])
    warm_store = fresh("warm")
    protocol.run_jobs(warm_jobs, warm_store, workers=1)

    def one_worker():
        spent: list[float] = []
        started = time.perf_counter()
        with timed_store(spent):
            summary = protocol.run_jobs(jobs, fresh("w1"), workers=1)
        store_share.append((sum(spent), time.perf_counter() - started))
        commits.append(len(spent))
        outcomes["w1"] = [o.status for o in summary.outcomes]
        job_walls.setdefault("w1", []).append(sum(o.wall_s for o in summary.outcomes))

    def two_workers():
        summary = protocol.run_jobs(jobs, fresh("w2"), workers=2)
        outcomes["w2"] = [o.status for o in summary.outcomes]
        job_walls.setdefault("w2", []).append(sum(o.wall_s for o in summary.outcomes))

    loads = {}
    timings = {}
    for name, fn in (("w1", one_worker), ("w2", two_workers)) * reps:
        with LoadMonitor() as load:
            t = interleaved({name: fn}, reps=1, chunk_s=0.0, warmup=0, clock=WALL)[name]
        timings.setdefault(name, []).append(t.median)
        loads.setdefault(name, []).append(load.other_cores)
    w1, w2 = statistics.median(timings["w1"]), statistics.median(timings["w2"])
    in_store, store_wall = sorted(store_share, key=lambda s: s[0] / s[1])[len(store_share) // 2]

    # MLflow mirror into a fresh SQLite store: one run (fixed cost), then the protocol's runs
    db = scratch / "mirror" / "mlflow.db"
    db.parent.mkdir(parents=True, exist_ok=True)
    uri = f"sqlite:///{db}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        started = time.perf_counter()
        first = mirror_to_mlflow(warm_store, uri)
        fixed_s = time.perf_counter() - started
        started = time.perf_counter()
        added = mirror_to_mlflow(Store(stores["w1"]), uri)
        runs_s = time.perf_counter() - started
    mirror_warnings = [str(w.message) for w in caught if "MLflow" in str(w.message)]
    parts = interleaved({"package_versions": package_versions, "git_commit": git_commit}, reps=3, chunk_s=0.05,
                        warmup=1, clock=WALL)

    n_jobs = len(jobs)
    info = {"experiment": experiment, "scale": "smoke", "jobs": n_jobs, "w1_s": timings["w1"], "w2_s": timings["w2"],
            "other_cores_busy": loads, "outcomes": outcomes, "store_s": in_store, "store_wall_s": store_wall,
            "mirror_fixed_s": fixed_s, "mirror_first_added": first, "mirror_runs_s": runs_s,
            "mirror_added": added, "mirror_warnings": mirror_warnings,
            "sum_of_job_walls_s": job_walls, "commits_per_run": commits[0] if commits else 0,
            "commit_parts_s": {k: v.median for k, v in parts.items()}}
    busy = max(loads["w2"])
    load_note = (f"other processes kept {busy:.2f} cores busy during workers=2"
                 + (" (the 2 workers did not have the machine to themselves)" if busy > 0.25 else ""))
    return [
        Result("jobs_2_workers_vs_1", w2, "s", w1, ratio=w1 / w2, goal=1.7,
               note=f"{n_jobs} jobs of {experiment} at scale smoke; {load_note}"),
        Result("store_commit_fraction", in_store, "s", store_wall, goal=0.02, op="<=",
               note=f"Store.commit_run + commit_pretrain (Parquet, JSON, rename) in a workers=1 run of {n_jobs} jobs"),
        Result("mlflow_mirror_fraction", fixed_s + runs_s, "s", store_wall, goal=0.02, op="<=",
               note=f"mirror_to_mlflow into a fresh SQLite store: {fixed_s:.2f} s for the first run (import, "
                    f"create, migrate), {runs_s:.2f} s for {added} more; reference = the workers=1 run's wall"),
        Result("mlflow_mirror_per_run_fraction", runs_s / max(added, 1), "s", store_wall / n_jobs, goal=0.02, op="<=",
               note="incremental mirror cost per run over one smoke job's wall time"),
    ], info


def scratch_dir() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="ncactl-bench-")
