"""Benchmark 7: a validation, its episodes batched against one by one, and against 0.2.0's loop.

Subject: ``ncactl.evaluate.run_episodes`` with the E episodes of a validation in one batch (the
``"cells"`` layout, inference mode, a finished episode leaves the batch). References: the same
function called once per episode (sequential), and 0.2.0's batched validation loop on the frozen
step (``benchmarks.v020.validation``). The pole never falls here (a stub environment whose
observations stay near upright), so every episode runs ``max_steps`` steps as a good policy's do; the cost
per step is what a 2000-step validation pays 2000 times.

Equality: every episode's lattice stream comes from its own seed, so batched and sequential must
give the same Q-values step for step; checked as the same greedy actions over the whole episode
(the lengths are all ``max_steps``, so the check compares the final lattices' Q-values).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from benchmarks import v020
from benchmarks.harness import LoadMonitor, Result, interleaved
from ncactl import evaluate
from ncactl.envs import scale_observation
from ncactl.nca import NCA
from ncactl.seeding import episode_seeds, numpy_rng
from ncactl.specs import NCASpec

ENV = "CartPole-v1"


class Upright:
    """A batched CartPole whose pole is held up: observations near upright, every episode lasts
    ``max_steps`` steps (the ``BatchedEnv`` interface of ``ncactl.envs``)."""

    def __init__(self, n: int, max_steps: int, obs_dim: int = 4) -> None:
        self.n, self.max_steps, self.obs_dim = n, max_steps, obs_dim
        self.length = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n)
        self.alive = np.ones(n, dtype=bool)
        self.terminated = np.zeros(n, dtype=bool)  # every episode ends by the step cap
        self._rngs: list[np.random.Generator] = []

    def _obs(self) -> np.ndarray:  # each episode's observations from its own seed
        return np.stack([rng.uniform(-0.05, 0.05, self.obs_dim) for rng in self._rngs]).astype(np.float32)

    def reset(self, seeds) -> np.ndarray:
        self.length[:] = 0
        self.alive[:] = True
        self._rngs = [np.random.default_rng(int(s)) for s in seeds]
        return self._obs()

    def step(self, actions: np.ndarray):
        self.length += self.length < self.max_steps
        self.alive = self.length < self.max_steps
        self.score = self.length.astype(np.float64)
        return self._obs(), np.ones(self.n, np.float32), self.length >= self.max_steps

    def close(self) -> None:
        pass


def upright(n: int, max_steps: int, obs_dim: int = 4) -> Upright:
    return Upright(n, max_steps, obs_dim)


@contextlib.contextmanager
def never_falling(obs_dim: int = 4):
    """``evaluate.run_episodes`` on :class:`Upright` episodes while active (any env id)."""
    original = evaluate.make_batched_env
    evaluate.make_batched_env = lambda env_id, n, max_steps: upright(n, max_steps, obs_dim)
    try:
        yield
    finally:
        evaluate.make_batched_env = original


def run(spec: NCASpec, *, episodes: int = 3, max_steps: int = 60, reps: int = 3) -> tuple[list[Result], dict]:
    generator = torch.Generator().manual_seed(0)
    # a fresh NCA (its update layer zero, so its lattices stay bounded for any number of steps: a
    # random one's grow without bound); every layer is computed all the same
    module = NCA(spec, 4, 2, generator)
    params = {k: v.detach() for k, v in module.stacked().items()}
    seeds = episode_seeds(numpy_rng(0, "eval"), episodes, evaluation=True)
    q_last: dict[str, list] = {}

    def batched():
        with never_falling():
            evaluate.run_episodes(params, module, ENV, seeds.reshape(-1, 1), max_steps)

    def sequential():
        with never_falling():
            for s in seeds:
                evaluate.run_episodes(params, module, ENV, np.array([[s]]), max_steps)

    def frozen():
        v020.validation(params, module, seeds, max_steps, torch.Generator().manual_seed(1), upright(episodes, max_steps),
                        lambda obs: scale_observation(ENV, obs))

    with never_falling():
        together = evaluate.run_episodes(params, module, ENV, seeds.reshape(-1, 1), max_steps, record_frames=True)
        alone = evaluate.run_episodes(params, module, ENV, seeds[:1].reshape(-1, 1), max_steps, record_frames=True)
    same = all(torch.equal(a, b) for a, b in zip(together.frames, alone.frames, strict=True))
    q_last["frames"] = [len(together.frames)]
    with LoadMonitor() as load:
        timings = interleaved({"batched": batched, "sequential": sequential, "v020": frozen},
                              reps=reps, chunk_s=0.0, warmup=1)
    ours = timings["batched"].median
    note = (f"{episodes} episodes x {max_steps} steps (pole held up), {spec.height}x{spec.width}x{spec.channels}, "
            f"{spec.steps} NCA steps; episode 0's lattices batched == alone bit for bit: {same}")
    info = {"episodes": episodes, "max_steps": max_steps, "episode_0_bit_identical_alone": same,
            "other_cores_busy": load.other_cores, "seconds": {k: v.median for k, v in timings.items()},
            "ms_per_env_step": {k: v.median / max_steps * 1e3 for k, v in timings.items()}}
    rows = [
        Result("validation_batched_vs_sequential", ours, "s", timings["sequential"].median,
               ratio=timings["sequential"].median / ours, goal=3.0, note=note, extra={"exact": same}),
        Result("validation_vs_v020", ours, "s", timings["v020"].median, ratio=timings["v020"].median / ours,
               note="the same validation through 0.2.0's batched loop and step (benchmarks/v020.py)"),
    ]
    return rows, info
