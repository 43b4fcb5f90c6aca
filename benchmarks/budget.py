"""Benchmark 8: the whole ``make reproduce`` at scale full, in machine hours on 2 cores, from unit costs.

Every job of the protocol (``protocol.expand`` of the Makefile's experiments, trainings another
job already does counted once, pre-trainings counted once per cache key and only where the
committed cache lacks them) is priced from unit costs measured here, in this process (thread CPU
time, medians):

- a DDQN learning step at the job's spec (``ddqn.learn``; CartPole, LunarLander, the mlp control);
- an acting env step (one lattice, ``run_env_step``) and a validation env step (3 episodes,
  ``run_episodes``), per lattice env step;
- a pre-training step per method (``pretrain``, the difference of two budgets);
- an ES lattice env step (the population pass of benchmark 2, per lattice env step); for the mlp
  control, which steps no lattice, its episode step in a batch of one fitness evaluation's episodes.

Episode lengths are not known before the runs: validation and ES episodes are priced at the
mean lengths the first reproduction stored (``results/runs``, read only), listed in the output;
``reproduce_machine_hours_long_validation`` prices every validation episode at the 2000-step cap.
Machine hours = job CPU hours / 2 (two jobs at a time on the two cores); the goal row scales
them to an idle machine by the ratio of this run's matmul peak to the idle one (an estimate: a
loaded machine slows memory-bound work more than the matmul). The environments' own
steps (numpy CartPole, Box2D LunarLander) and job start-up are left out. The unit costs are this
machine's at the time of the run; on a machine loaded by other processes they are higher.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from benchmarks.ddqn_step import Learner
from ncactl import evaluate
from ncactl.env_facts import env_info
from ncactl.nca import NCA, run_env_step
from ncactl.pretrain import pretrain
from ncactl.protocol import expand
from ncactl.seeding import episode_seeds, numpy_rng
from ncactl.specs import Experiments, RunSpec
from ncactl.store import Store, pretrain_key, training_key


def cpu_seconds(fn, reps: int = 3) -> float:
    """Median thread CPU seconds of ``fn()`` over ``reps`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(reps):
        started = time.thread_time()
        fn()
        times.append(time.thread_time() - started)
    return statistics.median(times)


def learn_step_s(spec: RunSpec) -> float:
    learner = Learner(spec, n_obs=env_info(spec.env.id).obs_dim, n_actions=env_info(spec.env.id).n_actions)
    return cpu_seconds(learner.ncactl_step)


def env_step_s(spec: RunSpec, episodes: int, max_steps: int = 20) -> float:
    """CPU seconds per lattice env step: acting (``episodes`` = 0: one lattice, the training layout)
    or a validation of ``episodes`` episodes that all run ``max_steps`` steps."""
    from benchmarks.validation import never_falling

    info = env_info(spec.env.id)
    module = NCA(spec.nca, info.obs_dim, info.n_actions, torch.Generator().manual_seed(0))
    params = {k: v.detach() for k, v in module.stacked().items()}
    if episodes == 0:
        x = torch.zeros(1, 1, *module.spec_shape())
        obs = torch.zeros(1, 1, info.obs_dim)
        fire = torch.Generator().manual_seed(0)

        def act():
            with torch.no_grad():
                run_env_step(params, x, obs, module, fire)
        return cpu_seconds(act, reps=5)
    seeds = episode_seeds(numpy_rng(0, "eval"), episodes, evaluation=True).reshape(-1, 1)

    def validate():
        with never_falling(info.obs_dim):
            evaluate.run_episodes(params, module, spec.env.id, seeds, max_steps)
    return cpu_seconds(validate) / (episodes * max_steps)


def pretrain_step_s(spec: RunSpec) -> float:
    """CPU seconds per pre-training step: budgets of 2 and 6 steps, the difference over 4."""
    def run(steps: int) -> float:
        short = spec.model_copy(update={"pretrain": spec.pretrain.model_copy(update={"steps": steps, "xi_every": 1000})})
        started = time.thread_time()
        pretrain(short, 0)
        return time.thread_time() - started
    return max(run(6) - run(2), 0.0) / 4


def stored_lengths(root: Path) -> dict[tuple[str, str, str], float]:
    """Mean stored validation / fitness episode length per (env, control, network) of the first reproduction."""
    rows = []
    for evals in root.glob("runs/experiment=*/variant=*/seed=*/evals.parquet"):
        spec = RunSpec.model_validate_json((evals.parent / "spec.json").read_text())
        rows.append(((spec.env.id, spec.control, spec.nca.network), float(pd.read_parquet(evals)["length"].mean())))
    groups: dict[tuple[str, str, str], list[float]] = {}
    for key, value in rows:
        groups.setdefault(key, []).append(value)
    return {key: float(np.nanmean(values)) for key, values in groups.items() if not np.isnan(values).all()}


IDLE_PEAK_GFLOPS = 166.2
"""fp32 matmul peak of this 2-core Xeon, one thread, idle (make bench of 2026-12-13)."""


def run(experiments: Experiments, root: Path, es_lattice_step_s: float, peak_gflops: float) -> tuple[list, dict]:
    from benchmarks.harness import Result

    store = Store(root, "full")
    lengths = stored_lengths(root)
    jobs, trainings, pre_keys = [], set(), {}
    for name in experiments.names:  # the Makefile's reproduce target trains every experiment
        for job in expand(experiments, [name], scale="full"):
            spec = job.spec
            if spec.pretrain.method != "none":
                key = pretrain_key(spec, job.seed)
                if key not in pre_keys and store.cached_pretrain(key) is None:
                    pre_keys[key] = spec
            if spec.stage == "train" and ("full", training_key(spec, job.seed)) not in trainings:
                trainings.add(("full", training_key(spec, job.seed)))
                jobs.append(spec)
    kinds = Counter((s.env.id, s.control, s.nca.network) for s in jobs)
    units: dict[str, float] = {}
    examples = {kind: next(s for s in jobs if (s.env.id, s.control, s.nca.network) == kind) for kind in kinds}
    cost: dict[str, float] = {}
    long_cost: dict[str, float] = {}
    for kind, spec in examples.items():
        label = "/".join(kind)
        if spec.control == "ddqn":
            units[f"{label} learning step"] = learn = learn_step_s(spec)
            units[f"{label} acting env step"] = act = env_step_s(spec, 0) if spec.nca.network == "nca" else 0.0
            units[f"{label} validation lattice env step"] = val = env_step_s(spec, spec.ddqn.validate_episodes)
            points = spec.ddqn.steps // spec.ddqn.validate_every
            episodes = points * spec.ddqn.validate_episodes
            base = spec.ddqn.steps * (learn + spec.ddqn.env_steps * act)
            cost[label] = base + episodes * lengths.get(kind, 200.0) * val
            long_cost[label] = base + episodes * spec.env.max_steps * val
        else:
            per_generation = 2 * spec.es.mu * spec.es.episodes * lengths.get(kind, 50.0)
            if spec.nca.network == "nca":
                step = es_lattice_step_s * (spec.nca.height * spec.nca.width) / 64
            else:  # the mlp steps no lattice: its own episode step, one fitness evaluation's episodes batched
                units[f"{label} episode step"] = step = env_step_s(spec, spec.es.episodes)
            cost[label] = long_cost[label] = spec.es.generations * per_generation * step
    methods = Counter(s.pretrain.method + ("/" + s.env.id if s.env.id != "CartPole-v1" else "") for s in pre_keys.values())
    for method in methods:
        spec = next(s for s in pre_keys.values()
                    if s.pretrain.method + ("/" + s.env.id if s.env.id != "CartPole-v1" else "") == method)
        units[f"pre-training step {method}"] = step = pretrain_step_s(spec)
        cost[f"pre-training {method}"] = long_cost[f"pre-training {method}"] = spec.pretrain.steps * step
    counts = {**{"/".join(k): v for k, v in kinds.items()}, **{f"pre-training {m}": v for m, v in methods.items()}}
    job_hours = sum(counts[k] * cost[k] for k in counts) / 3600
    long_hours = sum(counts[k] * long_cost[k] for k in counts) / 3600
    info = {"jobs": counts, "minutes_per_job": {k: v / 60 for k, v in cost.items()},
            "minutes_per_job_long_validation": {k: v / 60 for k, v in long_cost.items()},
            "unit_cpu_seconds": units, "stored_mean_episode_lengths": {"/".join(k): v for k, v in lengths.items()},
            "job_hours": job_hours}
    idle = peak_gflops / IDLE_PEAK_GFLOPS  # how much slower than idle this machine ran the matmul now
    info.update(matmul_peak_now=peak_gflops, idle_factor=idle)
    rows = [
        Result("reproduce_machine_hours", job_hours / 2 * idle, "h", goal=12.0, op="<=",
               note=f"whole make reproduce at scale full on 2 idle cores: job CPU hours {job_hours:.1f} / 2 as "
                    f"measured now, x {idle:.2f} (this run's matmul peak {peak_gflops:.0f} GFLOP/s over the idle "
                    f"{IDLE_PEAK_GFLOPS:.0f}); the first reproduction's mean episode lengths"),
        Result("reproduce_machine_hours_as_measured", job_hours / 2, "h",
               note="the same at this run's unit costs, unscaled (the machine as it was during the run)"),
        Result("reproduce_machine_hours_long_validation", long_hours / 2 * idle, "h",
               note="idle estimate with every validation episode at the 2000-step cap (policies that hold the pole)"),
    ]
    return rows, info
