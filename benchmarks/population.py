"""Benchmark 2: ES population evaluation in one batched rollout vs individuals one by one.

Subject: ``ncactl.evaluate.run_episodes`` with the whole population stacked (params [P, ...],
seeds [E, P]; finished episodes leave the batch). Reference: the same function called once per
individual (P = 1, its E episodes).

Fitness equality: with ``fire_rate = 1.0`` (no mask draws) and the same initial lattices for
every mode (``random_lattices`` is replaced by the same precomputed draw), every mode must give
the same score for every episode.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl import evaluate, nca
from ncactl.specs import NCASpec

ENV = "CartPole-v1"


def population(spec: NCASpec, members: int, generator: torch.Generator) -> tuple[nca.NCA, dict]:
    """An NCA and P individuals around it (as ES mutations would spread them)."""
    module = nca.NCA(spec, 4, 2, generator)
    params = {}
    for name, value in module.params.items():
        scale = 0.2 if name.startswith(("update_", "readout_")) else 0.05
        params[name] = value.detach().unsqueeze(0) + scale * torch.randn(members, *value.shape, generator=generator)
    return module, params


@contextlib.contextmanager
def fixed_lattices(lattices: torch.Tensor):
    """Make ``evaluate.random_lattices`` return ``lattices`` [n, C, H, W] (cloned) while active."""
    original = evaluate.random_lattices
    evaluate.random_lattices = lambda n, spec, generator: lattices[:n].clone()
    try:
        yield
    finally:
        evaluate.random_lattices = original


@torch.no_grad()
def first_step_q_diff(module: nca.NCA, params: dict, lattices: torch.Tensor,
                      generator: torch.Generator) -> tuple[float, float]:
    """max |Q(population in one call) - Q(member by member)| of one env step on the same lattices.

    Returns:
        (max abs diff, the same over max |Q|).
    """
    episodes, members = lattices.shape[:2]
    obs = torch.rand(episodes, members, 4, generator=generator) * 2 - 1
    with torch.no_grad():
        _, q_all = nca.run_env_step(params, lattices, obs, module, torch.Generator().manual_seed(1))
        q_one = torch.cat([nca.run_env_step({k: v[p:p + 1] for k, v in params.items()}, lattices[:, p:p + 1],
                                            obs[:, p:p + 1], module, torch.Generator().manual_seed(1))[1]
                           for p in range(members)], dim=1)
    diff = float((q_all - q_one).abs().max())
    return diff, diff / float(q_one.abs().max())


def run(spec: NCASpec, *, members: int = 40, episodes: int = 2, max_steps: int = 200, reps: int = 3) -> tuple[list[Result], dict]:
    generator = torch.Generator().manual_seed(0)
    spec = spec.model_copy(update={"fire_rate": 1.0})
    module, params = population(spec, members, generator)
    seeds = np.repeat(np.random.default_rng(0).integers(2**31, 2**32, size=episodes)[:, None], members, axis=1)
    lattices = nca.random_lattices(episodes * members, spec, generator).view(episodes, members, *module.spec_shape())

    last: dict[str, np.ndarray] = {}

    def batched():
        with fixed_lattices(lattices.reshape(episodes * members, *module.spec_shape())):
            last["batched"] = evaluate.run_episodes(params, module, ENV, seeds, max_steps).score

    def one_by_one():
        scores = []
        for p in range(members):
            with fixed_lattices(lattices[:, p]):
                single = {k: v[p:p + 1] for k, v in params.items()}
                result = evaluate.run_episodes(single, module, ENV, seeds[:, p:p + 1], max_steps)
            scores.append(result.score[:, 0])
        last["one_by_one"] = np.stack(scores, axis=1)

    with LoadMonitor() as load:
        timings = interleaved({"one_by_one": one_by_one, "batched": batched},
                              reps=reps, chunk_s=0.0, warmup=0)
    ref_scores = last["one_by_one"]
    mismatches = {k: int((last[k] != ref_scores).sum()) for k in ("batched",)}
    q_diff, q_rel = first_step_q_diff(module, params, lattices, generator)
    longest = int(ref_scores.max())
    useful = float(ref_scores.sum())  # lattice env-steps that belong to a running episode
    info = {"members": members, "episodes": episodes, "max_steps": max_steps, "fire_rate": 1.0,
            "score_mean": float(ref_scores.mean()), "score_max": longest,
            "batched_lattice_steps": longest * episodes * members, "useful_lattice_steps": useful,
            "one_by_one_lattice_steps": float(sum(ref_scores[:, p].max() * episodes for p in range(members))),
            "mismatched_episodes": mismatches, "first_step_q_max_abs_diff": q_diff, "first_step_q_max_rel_diff": q_rel,
            "max_abs_score_diff": {k: float(np.abs(last[k] - ref_scores).max()) for k in mismatches},
            "other_cores_busy": load.other_cores,
            "seconds": {k: v.median for k, v in timings.items()},
            "seconds_per_lattice_env_step": {
                "one_by_one": timings["one_by_one"].median / sum(ref_scores[:, p].max() * episodes for p in range(members)),
                "batched": timings["batched"].median / useful},
            "wall_seconds": {k: v.wall for k, v in timings.items()}}
    ref = timings["one_by_one"].median
    note = (f"P={members} x E={episodes}, max_steps {max_steps}, fire_rate 1.0; episodes whose score differs from "
            f"one-by-one: {mismatches} of {episodes * members} (fp32 rounding of grouped vs "
            f"single convs; a flipped near-tie argmax changes an episode); first env step max |dQ| {q_diff:.1e} = {q_rel:.1e} of max |Q|")
    results = [
        Result("es_population_batched_vs_one_by_one", timings["batched"].median, "s", ref,
               ratio=ref / timings["batched"].median, goal=10.0, note=note,
               extra={"fitness_equal": mismatches["batched"] == 0}),
    ]
    return results, info
