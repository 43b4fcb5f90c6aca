"""Run every benchmark, print the tables, write results/bench/latest.json (``make bench``).

    python -m benchmarks.run [--only nca,population,ddqn,validation,budget,jobs,memory] [--no-compile]
                             [--no-profile] [--quick] [--out results/bench/latest.json]

One torch thread (the project's rule: one thread per worker) except where a benchmark compares
workers. Single-thread timings are this thread's CPU time (see ``harness.CPU``), with the wall
time kept in the JSON; the parallel-jobs benchmark is wall time by nature. The machine may be
shared: the load other processes put on it is measured and printed with each benchmark.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from benchmarks import budget, ddqn_step, jobs, memory, nca_step, population, validation  # noqa: E402
from benchmarks.harness import LoadMonitor, Result, machine_info, table, write_json  # noqa: E402
from ncactl.specs import load_experiments  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ALL = ("nca", "population", "ddqn", "validation", "budget", "jobs", "memory")


def log(text: str = "") -> None:
    print(text, flush=True)


def background_load(seconds: float = 1.0) -> float:
    """Cores kept busy by other processes while this one sleeps."""
    with LoadMonitor() as load:
        time.sleep(seconds)
    return load.other_cores


def load_line(cores: float) -> str:
    total = os.cpu_count() or 1
    return (f"other processes kept {cores:.2f} of {total} cores busy"
            + (" -- the machine is shared; timings are this thread's CPU time, "
               "but caches, memory bandwidth and (for workers) cores are shared" if cores > 0.25 else ""))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default=",".join(ALL), help=f"comma-separated subset of {','.join(ALL)}")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile candidate")
    parser.add_argument("--no-profile", action="store_true", help="skip the DDQN step profile")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (noisier)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench" / "latest.json")
    args = parser.parse_args(argv)
    chosen = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = set(chosen) - set(ALL)
    if unknown:
        parser.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
    torch.set_num_threads(1)
    started = time.perf_counter()
    reps = 3 if args.quick else 7
    os.chdir(ROOT)
    experiments = load_experiments(ROOT / "experiments.yaml")
    full = experiments.resolve("table3", "implicit", "full")
    machine = machine_info()
    idle_load = background_load()
    machine["other_cores_busy_at_start"] = idle_load
    log(f"ncactl benchmarks on {machine['cpu']} ({machine['cores']} cores, {', '.join(machine['isa'])}), "
        f"torch {machine['torch']} ({machine['torch_cpu_capability']}), {torch.get_num_threads()} torch thread")
    log(f"at start: {load_line(idle_load)}")
    results: list[Result] = []
    details: dict = {}

    def section(title: str) -> None:
        log()
        log(f"== {title} " + "=" * max(0, 86 - len(title)))

    peak = None
    if "nca" in chosen:
        section("1. matmul peak and NCA step throughput")
        nca_spec = full.nca
        peak_start, per_size = nca_step.matmul_peak()
        log(f"fp32 matmul peak, 1 thread: {', '.join(f'n={n}: {g:.1f}' for n, g in per_size.items())} GFLOP/s")
        log(f"full-scale lattice: {nca_spec.height}x{nca_spec.width}, {nca_spec.channels} channels, perception "
            f"{nca_spec.perception_width}, hidden {nca_spec.hidden_width}; batches {nca_step.BATCHES}")
        measured, info = nca_step.run(nca_spec, reps=reps, use_compile=not args.no_compile, log=log)
        peak_end, per_size_end = nca_step.matmul_peak()
        peak = max(peak_start, peak_end)
        log(f"fp32 matmul peak again after the NCA runs: {peak_end:.1f} GFLOP/s; the peak used: {peak:.1f} GFLOP/s")
        log(f"during the NCA runs: {load_line(info['other_cores_busy'])}")
        log("FLOPs per cell from layer shapes (2*in*out per layer; fwd+bwd adds input and weight gradients); "
            "'x naive' is cell-updates/s over the naive sobel reference at the same batch and mode; "
            "'diff abs/rel' compares with the family's reference (output and every gradient); "
            "'spread' = (slowest - fastest repetition) / median")
        log(nca_step.candidate_table(measured, peak))
        summary = nca_step.summary_rows(measured, peak) + nca_step.training_path_rows(measured, peak)
        log(table(summary, "NCA step goals (best exact candidate per family)"))
        results += summary
        results.append(Result("matmul_peak_fp32_1thread", peak, "GFLOP/s",
                              note=f"max over sizes and over start/end of the NCA runs: start {per_size}, "
                                   f"end {per_size_end}"))
        details["nca"] = {"compile": info["compile"], "other_cores_busy": info["other_cores_busy"],
                          "wall_s": info["wall_s"]}
        details["nca_candidates"] = nca_step.candidate_rows(measured, peak)

    if "population" in chosen:
        section("2. one ES generation: the population in one batch vs one by one")
        if peak is None:
            peak, _ = nca_step.matmul_peak()
        es_run = experiments.resolve("table5", "es", "full")
        rows, info = population.run(es_run.nca, es_run.es, episodes=es_run.es.episodes, reps=2 if args.quick else 3,
                                    peak_gflops=peak)
        log(f"{info['members']} individuals x {info['episodes']} episodes, max_steps {info['max_steps']}, "
            f"fire rate {info['fire_rate']}: mean score {info['score_mean']:.1f}, longest {info['score_max']}; "
            f"{info['lattice_env_steps']:.0f} lattice env-steps")
        per = info["ms_per_lattice_env_step"]
        log("CPU ms per lattice env-step (N NCA steps of one lattice): " + ", ".join(f"{k} {v:.2f}" for k, v in per.items()))
        log(f"fitness of every individual batched == one by one, bit for bit: {info['fitness_equal']}")
        log(f"during the runs: {load_line(info['other_cores_busy'])}")
        log(table(rows, "ES generation"))
        results += rows
        details["population"] = info
        es_step = info["ms_per_lattice_env_step"]["batched"] / 1e3

    if "validation" in chosen:
        section("7. a validation: its episodes in one batch vs one by one, and vs 0.2.0")
        rows, info = validation.run(full.nca, reps=2 if args.quick else 3)
        log(f"{info['episodes']} episodes x {info['max_steps']} steps; ms per env step: "
            + ", ".join(f"{k} {v:.1f}" for k, v in info["ms_per_env_step"].items()))
        log(f"episode 0 batched == alone, bit for bit: {info['episode_0_bit_identical_alone']}")
        log(f"during the runs: {load_line(info['other_cores_busy'])}")
        log(table(rows, "validation"))
        results += rows
        details["validation"] = info

    if "ddqn" in chosen:
        section("3. DDQN learning step at the defaults: ncactl vs the frozen 0.2.0 step")
        if "nca" not in chosen:
            peak, _ = nca_step.matmul_peak()
        rows, info = ddqn_step.run(full, reps=min(reps, 5), with_profile=not args.no_profile, peak_gflops=peak)
        log(f"{info['shape']}; {info['step_gflop']:.1f} GFLOP per step; equality with 0.2.0: {info['equality']}")
        log(f"during the runs: {load_line(info['other_cores_busy'])}")
        log(table(rows, "DDQN step"))
        if "profile" in info:
            prof = info["profile"]
            log(f"profile of ncactl's step ({prof['step_ms_under_profiler']:.0f} ms per step under the profiler, "
                "self time by operator group):")
            for key, share in prof["fractions"].items():
                log(f"  {100 * share:5.1f}%  {key}")
            log("top operators by self CPU time:")
            log(prof["top_ops"])
        results += rows
        details["ddqn"] = {k: v for k, v in info.items() if k != "profile"}
        if "profile" in info:
            details["ddqn"]["profile_fractions"] = info["profile"]["fractions"]

    if "budget" in chosen:
        section("8. the whole make reproduce at scale full, from unit costs")
        if "population" not in chosen:
            es_run = experiments.resolve("table5", "es", "full")
            _, info = population.run(es_run.nca, es_run.es, episodes=es_run.es.episodes, reps=1)
            es_step = info["ms_per_lattice_env_step"]["batched"] / 1e3
        if peak is None:
            peak, _ = nca_step.matmul_peak()
        rows, info = budget.run(experiments, ROOT / "results", es_step, peak)
        log("jobs: " + ", ".join(f"{k} x{v}" for k, v in info["jobs"].items()))
        log("minutes per job: " + ", ".join(f"{k} {v:.1f}" for k, v in info["minutes_per_job"].items()))
        log("unit CPU seconds: " + ", ".join(f"{k} {v:.4f}" for k, v in info["unit_cpu_seconds"].items()))
        log("mean episode lengths stored by the first reproduction: "
            + ", ".join(f"{k} {v:.0f}" for k, v in info["stored_mean_episode_lengths"].items()))
        log(table(rows, "budget"))
        results += rows
        details["budget"] = info

    if "jobs" in chosen:
        section("4-5. parallel jobs, and the store's share of a smoke run")
        with jobs.scratch_dir() as scratch:
            rows, info = jobs.run(experiments, Path(scratch), reps=2 if args.quick else 3)
        log(f"{info['jobs']} jobs of {info['experiment']} at scale smoke: workers=1 {info['w1_s']} s, "
            f"workers=2 {info['w2_s']} s; outcomes {info['outcomes']}")
        log(f"during workers=1 / workers=2: other processes kept {info['other_cores_busy']} cores busy; "
            f"sum of the jobs' own wall times: {info['sum_of_job_walls_s']} s (a job that takes longer under "
            f"workers=2 shared its core)")
        log(f"store: {info['store_s']:.3f} s in commit_run/commit_pretrain of a {info['store_wall_s']:.2f} s run; "
            f"MLflow mirror: {info['mirror_fixed_s']:.2f} s for the first run into a fresh SQLite store, "
            f"{info['mirror_runs_s']:.2f} s for {info['mirror_added']} more"
            + (f"; warnings: {info['mirror_warnings']}" if info["mirror_warnings"] else ""))
        parts = info["commit_parts_s"]
        log(f"store commits: {info['commits_per_run']} in the workers=1 run ({info['store_s'] / max(info['commits_per_run'], 1) * 1e3:.1f} ms "
            f"each); inside commit_run, per call: package_versions {parts['package_versions'] * 1e3:.1f} ms, "
            f"git_commit {parts['git_commit'] * 1e3:.1f} ms (both constant per process)")
        log(table(rows, "jobs and store"))
        results += rows
        details["jobs"] = info

    if "memory" in chosen:
        section("6. peak memory of one worker (full-scale DDQN job, short budgets)")
        with jobs.scratch_dir() as scratch:
            rows, info = memory.run(Path(scratch))
        log(f"ru_maxrss {info['peak_kib'] / 2**20:.2f} GiB (after imports {info['after_imports_kib'] / 2**20:.2f} GiB), "
            f"job {info['status']} in {info['wall_s']:.1f} s")
        log(table(rows, "memory"))
        results += rows
        details["memory"] = info

    total_s = time.perf_counter() - started
    machine.update(other_cores_busy_at_end=background_load(0.5), bench_wall_s=total_s, benchmarks=chosen)
    candidates = details.pop("nca_candidates", [])
    section("summary")
    goal_rows = [r for r in results if r.goal is not None]
    log(table(goal_rows, "every goal"))
    met = sum(bool(r.met) for r in goal_rows)
    log(f"{met} of {len(goal_rows)} goals met; benchmark wall time {total_s:.0f} s")
    out = args.out if args.out.is_absolute() else ROOT / args.out
    write_json(results + candidates, machine, out, details)
    log(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
