"""One root seed per run, split into named, independent random streams.

Every random draw in ncactl comes from a generator made here, never from a global RNG, so the
same spec and seed give the same numbers (docs/design.md, reliability contract). Streams are derived
with ``numpy.random.SeedSequence`` from the root seed and a stable hash of the stream name, so
adding a stream never changes the numbers of the others.

An evaluation episode draws from its own stream (:class:`EpisodeStreams`, seeded by the episode's
env seed), so its score depends on that seed alone, never on the episodes batched beside it.
Code that draws from either kind of source calls :func:`uniform`.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import torch

STREAMS = (
    "init",  # parameter initialisation
    "lattice",  # fresh random lattices of every pool
    "fire",  # per-cell fire masks
    "inputs",  # random inputs and input positions of pre-training
    "explore",  # epsilon-greedy exploration
    "replay",  # replay memory sampling
    "mutation",  # ES crossover and mutation
    "env",  # training environment resets
    "eval",  # validation / evaluation episodes (seeds disjoint from training ones)
    "xi",  # the fixed protocol that measures xi during pre-training
    "reach",  # the input-reach diagnostic (ncactl criticality reach)
    "episode",  # one evaluation episode's lattice, fire masks and conditions, seeded by its env seed
    "lattice_episode",  # the greedy episode whose final lattice a run stores (lattice.parquet, Figs. 7 / 15)
)

EVAL_SEED_OFFSET = 2**31
"""Evaluation episode seeds live in [2**31, 2**32), training ones in [0, 2**31): never shared."""


def _sequence(seed: int, name: str) -> np.random.SeedSequence:
    if name not in STREAMS:
        raise KeyError(f"unknown random stream {name!r}; known: {', '.join(STREAMS)}")
    return np.random.SeedSequence([int(seed), zlib.crc32(name.encode())])


def numpy_rng(seed: int, name: str) -> np.random.Generator:
    """A numpy generator for stream ``name`` of run seed ``seed``."""
    return np.random.Generator(np.random.PCG64(_sequence(seed, name)))


def torch_generator(seed: int, name: str) -> torch.Generator:
    """A CPU torch generator for stream ``name`` of run seed ``seed``."""
    state = _sequence(seed, name).generate_state(2, dtype=np.uint32)
    generator = torch.Generator()
    generator.manual_seed(int(state[0]) << 32 | int(state[1]))
    return generator


ATTEMPT_SEED_BASE = 2**40
"""Sub-seeds of pre-training attempts 1, 2, ... lie in [2**40, 2**62), far from any run seed."""


def attempt_seed(seed: int, attempt: int) -> int:
    """The seed of pre-training attempt ``attempt`` of run seed ``seed`` (docs/method.md section 3).

    Attempt 0 is the run seed itself, so a single attempt is the pre-training an ungated run has;
    attempt k > 0 is derived from (seed, k) alone, so the same seed tries the same attempts.
    """
    if attempt == 0:
        return int(seed)
    state = np.random.SeedSequence([int(seed), zlib.crc32(b"attempt"), int(attempt)]).generate_state(2, dtype=np.uint32)
    return ATTEMPT_SEED_BASE + (int(state[0]) << 32 | int(state[1])) % (2**62 - ATTEMPT_SEED_BASE)


def episode_seeds(rng: np.random.Generator, n: int, *, evaluation: bool) -> np.ndarray:
    """Draw ``n`` environment reset seeds; evaluation seeds never collide with training ones.

    Returns:
        int64 array [n].
    """
    seeds = rng.integers(0, 2**31, size=n, dtype=np.int64)
    return seeds + EVAL_SEED_OFFSET if evaluation else seeds


class EpisodeStreams:
    """One random stream per episode, seeded by the episode's env seed (stream ``"episode"``).

    A batch of E episodes draws a tensor whose leading dimensions hold the E episodes (``[E, ...]``,
    or ``[1, E, ...]`` for a population layout): row e comes from episode e's stream alone, so an
    episode sees the same lattice, fire masks and perturbations whatever runs beside it. Each
    stream is read through a buffer refilled in blocks of ``block`` numbers (a fixed size, so the
    numbers an episode gets do not depend on the batch); every episode of a batch consumes the same
    count per draw, so one cursor serves all. Episodes sharing a seed share their draws (an ES
    population evaluated on common random numbers).

    Args:
        seeds: int [E] env seeds of the episodes, in batch order.
    """

    block = 4096

    def __init__(self, seeds) -> None:
        self._generators = [torch_generator(int(s), "episode") for s in np.asarray(seeds).reshape(-1)]
        self._buffer = torch.empty(len(self._generators), 0)
        self._cursor = 0

    def __len__(self) -> int:
        return len(self._generators)

    def rand(self, shape) -> torch.Tensor:
        """U[0, 1) float32 of ``shape``; its leading dimensions multiply to the number of episodes."""
        shape, n = tuple(shape), len(self)
        lead, k = 1, 0
        while lead != n:
            if k == len(shape) or lead > n:
                raise ValueError(f"shape {shape} does not start with {n} episodes")
            lead *= shape[k]
            k += 1
        count = int(np.prod(shape[k:], dtype=np.int64))
        return self._take(count).reshape(shape)

    def _take(self, count: int) -> torch.Tensor:
        """The next ``count`` numbers of every stream: [E, count]."""
        while self._buffer.shape[1] - self._cursor < count:
            fresh = torch.stack([torch.rand(self.block, generator=g) for g in self._generators])
            self._buffer = torch.cat([self._buffer[:, self._cursor:], fresh], dim=1)
            self._cursor = 0
        values = self._buffer[:, self._cursor:self._cursor + count]
        self._cursor += count
        return values

    def keep(self, index) -> None:
        """Keep only the episodes at positions ``index`` (long [E']) of the current batch, in that order."""
        positions = torch.as_tensor(index, dtype=torch.long)
        self._generators = [self._generators[i] for i in positions.tolist()]
        self._buffer = self._buffer[positions]


RandomSource = torch.Generator | EpisodeStreams


def uniform(shape, source: RandomSource) -> torch.Tensor:
    """U[0, 1) float32 of ``shape`` from a torch generator or from per-episode streams."""
    if isinstance(source, EpisodeStreams):
        return source.rand(shape)
    return torch.rand(shape, generator=source)


def uniform_steps(steps: int, shape, source: RandomSource) -> torch.Tensor:
    """``steps`` draws of :func:`uniform` ``(shape, source)`` in one call: [steps, *shape].

    Row t holds exactly the numbers the t-th of ``steps`` consecutive ``uniform(shape, source)``
    calls would return: a torch generator fills its output in order, and an episode stream hands
    each episode its next numbers in order, so drawing in bulk changes no stream.
    """
    shape = tuple(shape)
    if not isinstance(source, EpisodeStreams):
        return torch.rand((steps, *shape), generator=source)
    if steps == 0:
        return torch.empty((0, *shape))
    bulk = source.rand((len(source), steps * math.prod(shape) // len(source)))  # [E, steps * count]
    return bulk.view(len(source), steps, -1).transpose(0, 1).reshape(steps, *shape)
