"""Where the NCA meets the environment: batched episodes, robustness conditions, run metrics.

Validation (docs/method.md section 4): greedy policy from a fresh reset, a fresh random lattice that
persists through the episode, up to ``max_steps`` steps. Many episodes and many parameter sets
(an ES population) run in one batched computation: lattices ``[E, P, C, H, W]`` against
``E * P`` batched environments.

Every random draw of an episode (its fresh lattice, its fire masks, the noise and damage of a
condition) comes from the episode's own stream, seeded by its env seed
(:class:`ncactl.seeding.EpisodeStreams`, CODE_VERSION 0.3.0), and its lattices are computed in the
NCA's ``"cells"`` layout, whose numbers for a lattice do not depend on the lattices beside it: an
episode scores the same alone, in a batch of any size or in any population, bit for bit, so every
stored (env_seed, score) row can be replayed from its seed. Episodes run in inference mode, all of
a validation (or a population) in one batch, and a finished episode leaves the batch.

Robustness conditions (Variengien et al., "Towards self-organized control", robustness study):

- ``clean``: as validation.
- ``noisy-update``: every NCA update gets ``0.01 * U(-1, 1)`` noise before the fire mask (their
  ``add_noise``).
- ``damage``: every ``DAMAGE_PERIOD`` environment steps a random disc (radius 0.3-0.4 of the
  half-size, their ``damage_grids``) of the lattice is overwritten with U(-1, 1) noise.
- ``delete-input:<i>``: observation i's input cell(s) are silenced (the value 0 is written).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ncactl.env_facts import end_causes, env_info
from ncactl.envs import make_batched_env, scale_observation
from ncactl.nca import NCA, Params, run_env_step
from ncactl.pool import random_lattices
from ncactl.seeding import EpisodeStreams, RandomSource, uniform

DAMAGE_PERIOD = 50


@dataclass(frozen=True)
class Condition:
    name: str = "clean"
    deleted_input: int | None = None

    @staticmethod
    def parse(text: str, n_obs: int) -> Condition:
        if text in ("clean", "noisy-update", "damage"):
            return Condition(text)
        if text.startswith("delete-input:"):
            index = text.split(":", 1)[1]
            if not index.isdigit() or int(index) >= n_obs:
                raise ValueError(f"delete-input needs an observation index in 0..{n_obs - 1}, got {index!r}")
            return Condition("delete-input", int(index))
        raise ValueError(f"unknown condition {text!r}; use clean, noisy-update, damage or delete-input:<i>")


@dataclass
class Episodes:
    """Scores of E episodes for P parameter sets: score / length float/int [E, P]; ``end`` str
    [E, P], how each ended (``env_facts.end_causes``: cap, cart, pole or ended; ``overflow``: ended
    by ``overflow_ends``)."""

    score: np.ndarray
    length: np.ndarray
    end: np.ndarray
    frames: list | None = None


def damage_mask(batch: int, height: int, width: int, generator: RandomSource) -> Tensor:
    """A random disc per lattice (centre U[-0.5, 0.5]^2, radius U[0.3, 0.4], lattice in [-1, 1]^2).

    Returns:
        bool [batch, 1, 1, H, W].
    """
    rows = torch.linspace(-1, 1, height).view(1, height, 1)
    cols = torch.linspace(-1, 1, width).view(1, 1, width)
    centre = uniform((batch, 2), generator) - 0.5
    radius = 0.3 + 0.1 * uniform((batch,), generator)
    distance = (rows - centre[:, 0, None, None]) ** 2 + (cols - centre[:, 1, None, None]) ** 2
    return (distance <= radius[:, None, None] ** 2).view(batch, 1, 1, height, width)


@torch.inference_mode()
def run_episodes(params: Params, nca: NCA, env_id: str, seeds: np.ndarray, max_steps: int,
                 condition: Condition = Condition(), record_frames: bool = False,
                 overflow_ends: float | None = None) -> Episodes:
    """Greedy episodes for P parameter sets at once.

    Args:
        params: population parameters, tensors [P, ...], on the device the episodes run on.
        seeds: int [E, P] env seeds (episode e of member p): each seeds its reset and its own
            random stream (lattice, fire masks, condition; module doc).
        record_frames: keep the lattice after every env step (episode 0, member 0).
        overflow_ends: end an episode, before it acts, once any value of its lattice exceeds
            this in magnitude (the ES option ``es.overflow_ends``); None: never.
    Returns:
        Episodes with score and length [E, P].
    """
    episodes, members = seeds.shape
    n = episodes * members
    env = make_batched_env(env_id, n, max_steps)
    obs = env.reset(seeds.reshape(-1))
    # Finished episodes leave the computation. One parameter set: the episodes are a batch [n, 1];
    # several: every (episode, member) pair is a population member of batch 1 [1, n] with its
    # member's parameters, so pairs can leave independently.
    shared = members == 1
    device = next(iter(params.values())).device  # the episodes run where the parameters are
    pairs = torch.arange(members, device=device).repeat(episodes)
    flat = params if shared else {k: v[pairs] for k, v in params.items()}
    streams = EpisodeStreams(seeds.reshape(-1))  # row i: flat pair i (episode-major), as x
    x = random_lattices(n, nca.spec, streams).view(n, 1, *nca.spec_shape()).to(device)
    if not shared:
        x = x.transpose(0, 1)
    running = np.arange(n)  # flat indices (episode-major) of the pairs still stepping
    actions = np.zeros(n, dtype=np.int64)
    overflow_ended = np.zeros(n, dtype=bool)
    frames = [] if record_frames else None
    noise = 0.01 if condition.name == "noisy-update" else 0.0
    for t in range(max_steps):
        scaled = torch.from_numpy(scale_observation(env_id, obs[running]))
        scaled = scaled.view(-1, 1, scaled.shape[-1]) if shared else scaled.unsqueeze(0)
        if condition.deleted_input is not None:
            scaled[..., condition.deleted_input] = 0.0
        x, q = run_env_step(flat, x, scaled, nca, streams, update_noise=noise, layout="cells")
        x = apply_condition(x, condition, t, streams)
        if frames is not None and running[0] == 0:
            frames.append(x[0, 0].clone())
        actions[running] = q.argmax(dim=-1).reshape(-1).cpu().numpy()
        if overflow_ends is not None:
            overflowed = (x.abs().flatten(2).amax(dim=2) > overflow_ends).reshape(-1).cpu().numpy()
            env.alive[running[overflowed]] = False  # ended here: not stepped, scored as it stands
            overflow_ended[running[overflowed]] = True
        obs, _, done = env.step(actions)
        if done.all():
            break
        keep = ~done[running]
        if not keep.all():
            running = running[keep]
            index = torch.from_numpy(np.flatnonzero(keep))
            streams.keep(index)
            index = index.to(device)
            if shared:
                x = x[index]
            else:
                x = x[:, index]
                flat = {k: v[index] for k, v in flat.items()}
    score = env.score.reshape(episodes, members).copy()
    length = env.length.reshape(episodes, members).copy()
    end = np.where(overflow_ended, "overflow", end_causes(env_id, obs, env.terminated))  # finished episodes keep their last obs
    end = end.reshape(episodes, members)
    env.close()
    return Episodes(score, length, end, frames)


def apply_condition(x: Tensor, condition: Condition, t: int, generator: RandomSource) -> Tensor:
    """Perturb lattices [E, P, C, H, W] after environment step ``t`` as the condition says."""
    if condition.name == "damage" and (t + 1) % DAMAGE_PERIOD == 0:
        e, p, c, h, w = x.shape
        disc = damage_mask(e * p, h, w, generator).view(e, p, 1, h, w).to(x.device)
        noise = uniform(x.shape, generator).to(x.device) * 2 - 1
        return torch.where(disc, noise, x)
    return x


def curve_metrics(steps: np.ndarray, scores: np.ndarray, env_id: str) -> dict[str, float | bool]:
    """Per-run metrics of a validation curve (docs/method.md section 7).

    Args:
        steps: [V] optimisation steps / generations of the validation points.
        scores: [V] mean validation score at each point.
    Returns:
        max_score, mean_score (over the whole curve), first_above_low / first_above_high (step,
        NaN if never), propensity (ever above the low threshold), success (above the high one;
        LunarLander: a point whose mean over its episodes holds above 200).
    """
    info = env_info(env_id)
    if len(scores) == 0:
        return {"max_score": math.nan, "mean_score": math.nan, "first_above_low": math.nan,
                "first_above_high": math.nan, "propensity": False, "success": False}
    above_low, above_high = scores > info.success_low, scores > info.success_high
    return {
        "max_score": float(scores.max()),
        "mean_score": float(scores.mean()),
        "first_above_low": float(steps[above_low.argmax()]) if above_low.any() else math.nan,
        "first_above_high": float(steps[above_high.argmax()]) if above_high.any() else math.nan,
        "propensity": bool(above_low.any()),
        "success": bool(above_high.any()),
    }
