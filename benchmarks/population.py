"""Benchmark 2: one ES generation with the population evaluated in one batch vs one by one.

Subject: a generation as ``ncactl.es.train_es`` runs it: the fitness of all 2*mu individuals from
``ncactl.evaluate.run_episodes`` with the whole population stacked (params [P, ...], seeds
[E, P]; the ``"cells"`` layout, inference mode, finished episodes leave the batch), then
``es.next_generation``. Reference: the same generation with each individual's fitness from its
own call (P = 1, its E episodes batched).

Fitness equality: an episode's numbers do not depend on the population it runs in (the
``"cells"`` layout), so both must give every individual the same fitness bit for bit, at the
spec's own fire rate.

Compute bound: the FLOPs of the lattice env-steps the batched pass computes (layer shapes, as in
benchmark 1) at the matmul peak measured in the same run; ``es_generation_compute_bound`` is how
far the batched pass is from it.
"""

from __future__ import annotations

import numpy as np
import torch

from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl import es, evaluate, nca
from ncactl.seeding import episode_seeds, numpy_rng
from ncactl.specs import ESSpec, NCASpec

ENV = "CartPole-v1"


def population(spec: NCASpec, members: int, generator: torch.Generator) -> tuple[nca.NCA, es.Population]:
    """An NCA and P individuals around it (as ES mutations would spread them)."""
    module = nca.NCA(spec, 4, 2, generator)
    params = {}
    for name, value in module.params.items():
        scale = 0.2 if name.startswith(("update_", "readout_")) else 0.05
        params[name] = value.detach().unsqueeze(0) + scale * torch.randn(members, *value.shape, generator=generator)
    start = es.initial_population(module.snapshot(), members, ESSpec())
    return module, es.Population(params, start.sigma, start.p)


def lattice_step_flops(spec: NCASpec) -> float:
    """FLOPs of one lattice env-step (N NCA steps, layer shapes; post- and pre-process left out)."""
    perception, hidden = nca.core_widths(spec, 4)
    written = spec.channels - 1 if spec.post_process else spec.channels
    per_cell = 2 * (9 * spec.channels * perception + perception * hidden + hidden * written)
    return spec.height * spec.width * per_cell * (spec.steps - 1)


def run(spec: NCASpec, es_spec: ESSpec, *, episodes: int, max_steps: int = 200, reps: int = 3,
        peak_gflops: float | None = None) -> tuple[list[Result], dict]:
    generator = torch.Generator().manual_seed(0)
    members = 2 * es_spec.mu
    module, pop = population(spec, members, generator)
    seeds = episode_seeds(numpy_rng(0, "eval"), episodes, evaluation=True)
    last: dict[str, np.ndarray] = {}

    def batched():
        result = evaluate.run_episodes(pop.params, module, ENV, np.repeat(seeds[:, None], members, axis=1), max_steps)
        last["batched"], last["lengths"] = result.score.mean(axis=0), result.length
        es.next_generation(pop, last["batched"], es_spec, torch.Generator().manual_seed(1))

    def one_by_one():
        fitness = [evaluate.run_episodes({k: v[i:i + 1] for k, v in pop.params.items()}, module, ENV,
                                         seeds.reshape(-1, 1), max_steps).score.mean() for i in range(members)]
        last["one_by_one"] = np.array(fitness)
        es.next_generation(pop, last["one_by_one"], es_spec, torch.Generator().manual_seed(1))

    with LoadMonitor() as load:
        timings = interleaved({"one_by_one": one_by_one, "batched": batched}, reps=reps, chunk_s=0.0, warmup=0)
    equal = bool(np.array_equal(last["batched"], last["one_by_one"]))
    lengths = last["lengths"]
    computed = float(lengths.sum())  # lattice env-steps of running episodes: the batched pass computes only those
    ours, ref = timings["batched"].median, timings["one_by_one"].median
    gflops = computed * lattice_step_flops(spec) / ours / 1e9
    info = {"members": members, "episodes": episodes, "max_steps": max_steps, "fire_rate": spec.fire_rate,
            "score_mean": float(lengths.mean()), "score_max": int(lengths.max()), "lattice_env_steps": computed,
            "fitness_equal": equal, "other_cores_busy": load.other_cores, "gflops": gflops,
            "seconds": {k: v.median for k, v in timings.items()},
            "ms_per_lattice_env_step": {k: v.median / computed * 1e3 for k, v in timings.items()}}
    note = (f"P={members} x E={episodes}, max_steps {max_steps}, fire rate {spec.fire_rate}; fitness of every "
            f"individual batched == one by one bit for bit: {equal}; batched pass {gflops:.1f} GFLOP/s")
    rows = [Result("es_generation_vs_one_by_one", ours, "s", ref, ratio=ref / ours, goal=10.0, note=note,
                   extra={"fitness_equal": equal})]
    if peak_gflops:
        rows.append(Result("es_generation_compute_bound", peak_gflops / gflops, "x", None, goal=1.5, op="<=",
                           note=f"matmul peak {peak_gflops:.0f} GFLOP/s over the batched pass's {gflops:.1f} GFLOP/s "
                                "(layer-shape FLOPs of the lattice env-steps it computes)"))
    return rows, info
