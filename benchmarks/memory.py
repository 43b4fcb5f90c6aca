"""Benchmark 6: peak memory (ru_maxrss) of one worker running one full-scale DDQN job.

A child process (``python -m benchmarks.memory RESULTS_DIR``) runs ``protocol.run_locked`` on
table3/implicit at scale ``full`` with short budgets (the lattice, NCA and replay sizes stay
full-scale; only the step counts shrink), then prints its ru_maxrss and the RSS it had after
importing everything, as JSON. A fresh process, so nothing else this benchmark run did counts.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

from benchmarks.harness import Result

PRETRAIN_STEPS, DDQN_STEPS, VALIDATE_EVERY = 10, 30, 15


def _rss_now_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def child(results: str) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from ncactl import protocol
    from ncactl.specs import load_experiments
    from ncactl.store import Store

    spec = load_experiments("experiments.yaml").resolve("table3", "implicit", "full")
    spec = spec.model_copy(update={
        "pretrain": spec.pretrain.model_copy(update={"steps": PRETRAIN_STEPS}),
        "ddqn": spec.ddqn.model_copy(update={"steps": DDQN_STEPS, "validate_every": VALIDATE_EVERY})})
    imported_kib = _rss_now_kib()
    store = Store(results)
    store.ensure_writable()
    outcome = protocol.run_locked(protocol.Job(spec, 0), results, force=True)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"peak_kib": peak_kib, "after_imports_kib": imported_kib, "status": outcome.status,
                      "reason": outcome.reason, "wall_s": outcome.wall_s,
                      "lattice_pool": spec.ddqn.lattice_pool, "memory": spec.ddqn.memory}))


def run(results: Path) -> tuple[list[Result], dict]:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, "-m", "benchmarks.memory", str(results)], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"memory child failed: {proc.stderr[-2000:]}")
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    gib = info["peak_kib"] / 2**20
    note = (f"table3/implicit at scale full, pretrain {PRETRAIN_STEPS} + DDQN {DDQN_STEPS} steps "
            f"(status {info['status']}); {info['after_imports_kib'] / 2**20:.2f} GiB of it is the imports")
    return [Result("worker_peak_memory", gib, "GiB", None, goal=2.0, op="<=", note=note)], info


if __name__ == "__main__":
    child(sys.argv[1])
