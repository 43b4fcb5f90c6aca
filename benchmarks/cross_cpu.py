"""Do forced CPU kernels change a training run's bytes, and what do they cost? (README, reproducibility)

    python -m benchmarks.cross_cpu [--repeats 1] [--settings native,aten-avx2,...]

Runs one short training (implicit pre-training then DDQN with validation, the full-scale lattice
8 x 8 x 12 and N = 24 NCA steps, tiny budgets) in a fresh child process per kernel setting and
prints, per setting, the hash of its metrics and evals and its wall time. A setting is a set of
environment variables read when torch loads:

- ``ATEN_CPU_CAPABILITY`` (default | avx2 | avx512): which build of ATen's vectorised CPU
  kernels (elementwise ops, reductions, softmax, ...) runs;
- ``MKL_CBWR`` (COMPATIBLE | AVX2 | AVX512 ...): MKL's conditional bitwise reproducibility, the
  code path of the BLAS calls (matmul, ``linear``);
- ``ONEDNN_MAX_CPU_ISA`` (SSE41 | AVX2 | AVX512_CORE ...): the highest instruction set oneDNN's
  JIT may use (convolutions).

Forcing them on one CPU emulates what a CPU with that instruction set would run (the same
kernels), which is the closest this machine can come to a second machine. Settings with equal
hashes run the same arithmetic; a setting whose hash does not depend on what the CPU offers is a
candidate portable mode.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

from ncactl.machine import KERNEL_VARIABLES, PORTABLE_KERNELS

SETTINGS: dict[str, dict[str, str]] = {
    "native": {},
    "aten-avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "aten-default": {"ATEN_CPU_CAPABILITY": "default"},
    "mkl-avx2": {"MKL_CBWR": "AVX2"},
    "mkl-compatible": {"MKL_CBWR": "COMPATIBLE"},
    "onednn-avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    "onednn-sse41": {"ONEDNN_MAX_CPU_ISA": "SSE41"},
    # what an AVX2-only CPU runs (every library at AVX2), emulated here
    "as-avx2-cpu": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
    # the portable mode (Makefile PORTABLE=1): MKL and oneDNN pinned to AVX2, ATen as the CPU offers
    "portable": dict(PORTABLE_KERNELS),
    # the lowest common denominator, and the same with ATen's vector kernels of AVX2 / AVX-512
    "baseline": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE", "ONEDNN_MAX_CPU_ISA": "SSE41"},
    "baseline-aten-avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "COMPATIBLE", "ONEDNN_MAX_CPU_ISA": "SSE41"},
    "baseline-aten-avx512": {"ATEN_CPU_CAPABILITY": "avx512", "MKL_CBWR": "COMPATIBLE", "ONEDNN_MAX_CPU_ISA": "SSE41"},
}

# The full-scale lattice (experiments.yaml defaults) with budgets of a few seconds.
OVERRIDES = {
    "env": {"max_steps": 60},
    "pretrain": {"steps": 10, "corr_steps": 8, "corr_warmup": 4, "xi_every": 10},
    "ddqn": {"steps": 10, "batch": 16, "validate_every": 5, "validate_episodes": 2, "eps_steps": 10,
             "early_memory": 100, "memory": 400, "lattice_pool": 128},
}


def frame_hash(frame) -> str:
    """sha256 of a frame's values (row order included), independent of the Parquet writer."""
    import pandas as pd

    return hashlib.sha256(pd.util.hash_pandas_object(frame, index=False).values.tobytes()).hexdigest()


def child() -> None:
    """One training in this process; print a JSON line with its hashes and timings."""
    import torch

    from ncactl.ddqn import train_ddqn
    from ncactl.nca import build_nca
    from ncactl.pretrain import pretrain
    from ncactl.specs import RunSpec, deep_merge, load_experiments
    from ncactl.store import RunRecorder

    torch.set_num_threads(1)
    base = load_experiments("experiments.yaml").resolve("table3", "implicit", "full")
    spec = RunSpec.model_validate(deep_merge(base.model_dump(mode="json"), OVERRIDES))
    recorder = RunRecorder()
    started, cpu = time.perf_counter(), time.process_time()
    pre = pretrain(spec, 0, recorder.logger("pretrain"))
    pre_s = time.perf_counter() - started
    state = pre.state if pre.state else build_nca(spec, 0).snapshot()
    result = train_ddqn(spec, 0, state, recorder.logger("train"))
    for step, episode, env_seed, score, length in result.evals:
        recorder.add_eval("validation", step, episode, env_seed, score, length)
    metrics = recorder.metrics_frame()
    print(json.dumps({
        "capability": torch.backends.cpu.get_cpu_capability(),
        "metrics": frame_hash(metrics)[:16], "pretrain": frame_hash(metrics[metrics.stage == "pretrain"])[:16],
        "evals": frame_hash(recorder.evals_frame())[:16], "pretrain_s": pre_s,
        "wall_s": time.perf_counter() - started, "cpu_s": time.process_time() - cpu,
    }), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated subset of {','.join(SETTINGS)}")
    parser.add_argument("--repeats", type=int, default=1, help="runs per setting, interleaved (timings: the fastest)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child()
        return 0
    names = [n.strip() for n in args.settings.split(",") if n.strip()]
    unknown = sorted(set(names) - set(SETTINGS))
    if unknown:
        parser.error(f"unknown settings {', '.join(unknown)}; known: {', '.join(SETTINGS)}")
    base_env = {k: v for k, v in os.environ.items() if k not in KERNEL_VARIABLES}
    base_env["OMP_NUM_THREADS"] = "1"
    runs: dict[str, list[dict]] = {name: [] for name in names}
    for _ in range(args.repeats):  # interleaved, so a change in the machine's load hits every setting
        for name in names:
            out = subprocess.run([sys.executable, "-m", "benchmarks.cross_cpu", "--child"], capture_output=True,
                                 text=True, env={**base_env, **SETTINGS[name]}, check=True)
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
    rows = []
    for name in names:
        stable = len({(r["metrics"], r["evals"]) for r in runs[name]}) == 1
        best = min(runs[name], key=lambda r: r["cpu_s"])
        rows.append({"setting": name, **best, "stable": stable})
        print(f"{name:22s} capability {best['capability']:8s} metrics {best['metrics']} evals {best['evals']} "
              f"pretrain {best['pretrain']}  cpu {best['cpu_s']:.2f} s  wall {best['wall_s']:.2f} s"
              + ("" if stable else "  UNSTABLE"), flush=True)
    native = next((r for r in rows if r["setting"] == "native"), rows[0])
    print(f"\nCPU time relative to {native['setting']} (fastest of {args.repeats}; > 1 = slower):")
    for row in rows:
        same = row["metrics"] == native["metrics"] and row["evals"] == native["evals"]
        print(f"  {row['setting']:22s} {row['cpu_s'] / native['cpu_s']:.2f}x  "
              f"{'same bytes' if same else 'different bytes'} as {native['setting']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
