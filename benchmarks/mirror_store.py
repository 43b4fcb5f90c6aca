"""A full MLflow mirror of a store into a fresh database: wall time, CPU time and database size.

    python -m benchmarks.mirror_store [--results results] [--runs N] [--out FILE]

Copies the store's run folders (every scale; the first ``--runs`` of them, spread evenly, when
given) to a scratch directory, so the store itself is never written, and times ``ncactl sync``'s
function on the copy (import and database creation included). Issue 24's goal: the committed
store in at most 60 s and 150 MB.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
import warnings
from pathlib import Path

from benchmarks.harness import LoadMonitor, Result, machine_info, table, write_json


def copy_store(results: Path, target: Path, runs: int | None) -> int:
    """Copy the run folders of ``results`` (all, or ``runs`` spread evenly) into ``target``."""
    folders = sorted(p.parent for p in results.glob("**/runs/experiment=*/variant=*/seed=*/manifest.json"))
    if runs is not None and runs < len(folders):
        folders = [folders[round(i * (len(folders) - 1) / max(runs - 1, 1))] for i in range(runs)]
    for folder in folders:
        shutil.copytree(folder, target / folder.relative_to(results))
    return len(folders)


def measure(results: Path, runs: int | None = None) -> Result:
    """Mirror a copy of ``results`` into a fresh SQLite database; one row (seconds, wall)."""
    with tempfile.TemporaryDirectory(prefix="ncactl-mirror-") as scratch:
        root = Path(scratch) / "results"
        count = copy_store(results, root, runs)
        cpu = resource.getrusage(resource.RUSAGE_SELF)
        with LoadMonitor() as load, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            started = time.perf_counter()
            from ncactl.store import Store, mirror_to_mlflow  # the import is part of a sync's cost

            written = mirror_to_mlflow(Store(root))
            wall = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_SELF)
        size = sum(p.stat().st_size for p in root.glob("mlflow.db*"))
        artifacts = sum(p.stat().st_size for p in (root / "mlartifacts").rglob("*") if p.is_file())
    problems = [str(w.message) for w in caught if "MLflow" in str(w.message)]
    return Result("mlflow_full_sync", wall, "s", goal=60.0, op="<=",
                  note=f"{written} of {count} run folders into a fresh SQLite store: {size / 1e6:.1f} MB database, "
                       f"{artifacts / 1e6:.1f} MB artifacts; other processes kept {load.other_cores:.2f} cores busy"
                       + (f"; warnings: {problems}" if problems else ""),
                  extra={"runs": count, "written": written, "db_bytes": size, "artifact_bytes": artifacts,
                         "cpu_s": (after.ru_utime + after.ru_stime) - (cpu.ru_utime + cpu.ru_stime),
                         "other_cores_busy": load.other_cores})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--runs", type=int, default=None, help="mirror this many run folders (default: all)")
    parser.add_argument("--out", type=Path, default=Path("results/bench/mirror.json"))
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    row = measure(args.results, args.runs)
    print(table([row], "MLflow mirror"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json([row], machine_info(), args.out)


if __name__ == "__main__":
    main()
