"""One root seed per run, split into named, independent random streams.

Every random draw in ncactl comes from a generator made here, never from a global RNG, so the
same spec and seed give the same numbers (DESIGN.md, reliability contract). Streams are derived
with ``numpy.random.SeedSequence`` from the root seed and a stable hash of the stream name, so
adding a stream never changes the numbers of the others.
"""

from __future__ import annotations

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


def episode_seeds(rng: np.random.Generator, n: int, *, evaluation: bool) -> np.ndarray:
    """Draw ``n`` environment reset seeds; evaluation seeds never collide with training ones.

    Returns:
        int64 array [n].
    """
    seeds = rng.integers(0, 2**31, size=n, dtype=np.int64)
    return seeds + EVAL_SEED_OFFSET if evaluation else seeds
