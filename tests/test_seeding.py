"""Named random streams (ncactl.seeding): hand-checked derivations, independence, and the rule that
library code seeds nothing itself (issue 25, item 9)."""

from __future__ import annotations

import ast
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from ncactl.seeding import (
    ATTEMPT_SEED_BASE,
    EVAL_SEED_OFFSET,
    STREAMS,
    EpisodeStreams,
    attempt_seed,
    episode_seeds,
    numpy_rng,
    torch_generator,
    uniform,
    uniform_steps,
)
from tests.source_rules import offenders, rule_hits

OWN_SEEDS = {
    "seeding.py": "makes the streams",
    "criticality.py": "the Ising study is seeded by its own --seed (no run, no streams)",
    "pretrain.py": "the xi protocol's fire generator is seeded from a draw of the run's xi stream",
    "report/stats.py": "the bootstrap takes an explicit seed or Generator from its caller",
}


def test_a_stream_is_the_seed_sequence_of_seed_and_the_crc_of_its_name() -> None:
    expected = np.random.Generator(np.random.PCG64(np.random.SeedSequence([5, zlib.crc32(b"replay")])))
    assert numpy_rng(5, "replay").integers(0, 2**62, 4).tolist() == expected.integers(0, 2**62, 4).tolist()
    state = np.random.SeedSequence([5, zlib.crc32(b"init")]).generate_state(2, dtype=np.uint32)
    twin = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
    assert torch.equal(torch.rand(8, generator=torch_generator(5, "init")), torch.rand(8, generator=twin))


def test_streams_are_reproducible_distinct_and_blind_to_the_global_rng() -> None:
    torch.manual_seed(123)
    np.random.seed(123)
    first = {name: torch.rand(16, generator=torch_generator(0, name)) for name in STREAMS}
    torch.manual_seed(999)
    np.random.seed(999)
    assert all(torch.equal(first[name], torch.rand(16, generator=torch_generator(0, name))) for name in STREAMS)
    assert len({tuple(v.tolist()) for v in first.values()}) == len(STREAMS)
    assert not torch.equal(first["init"], torch.rand(16, generator=torch_generator(1, "init")))
    with pytest.raises(KeyError, match="unknown random stream"):
        numpy_rng(0, "bogus")


def test_attempt_seeds_keep_attempt_0_and_put_the_others_far_from_run_seeds() -> None:
    assert attempt_seed(7, 0) == 7
    later = [attempt_seed(7, k) for k in range(1, 6)]
    assert later == [attempt_seed(7, k) for k in range(1, 6)] and len(set(later)) == 5
    assert all(ATTEMPT_SEED_BASE <= s < 2**62 for s in later)
    assert attempt_seed(8, 1) not in later


def test_evaluation_episode_seeds_never_meet_training_ones() -> None:
    training = episode_seeds(numpy_rng(0, "env"), 1000, evaluation=False)
    evaluation = episode_seeds(numpy_rng(0, "eval"), 1000, evaluation=True)
    assert training.dtype == evaluation.dtype == np.int64
    assert (training >= 0).all() and (training < EVAL_SEED_OFFSET).all()
    assert (evaluation >= EVAL_SEED_OFFSET).all() and (evaluation < 2**32).all()


@pytest.mark.parametrize("source", ["generator", "episodes"])
def test_uniform_steps_is_the_same_numbers_as_consecutive_uniform_calls(source: str) -> None:
    def make():
        return torch_generator(3, "fire") if source == "generator" else EpisodeStreams([11, 12])

    bulk = uniform_steps(5, (2, 3), make())
    one_by_one, stream = [], make()
    for _ in range(5):
        one_by_one.append(uniform((2, 3), stream))
    assert torch.equal(bulk, torch.stack(one_by_one))
    assert uniform_steps(0, (2, 3), make()).shape == (0, 2, 3)


def own_seed(node: ast.Call) -> str | None:
    """A seed made outside the streams: ``manual_seed``, a fresh numpy generator or seed sequence,
    or a stream whose seed is arithmetic on another (``numpy_rng(seed + 7, ...)``)."""
    name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
    if name in ("manual_seed", "default_rng", "seed", "SeedSequence"):
        return f"{name}()"
    if name in ("numpy_rng", "torch_generator") and node.args and isinstance(node.args[0], ast.BinOp):
        return f"{name}() of a derived seed"
    return None


def test_library_code_seeds_nothing_outside_the_named_streams() -> None:
    found = offenders(own_seed, OWN_SEEDS)
    assert found == {}, f"use a named stream of ncactl.seeding: {found}"


def test_the_seeding_scan_finds_each_kind_of_breach(tmp_path: Path) -> None:
    source = ("def f(seed):\n"
              "    torch.Generator().manual_seed(0)\n"
              "    numpy_rng(seed + 7, 'eval')\n"
              "    np.random.default_rng(3)\n"
              "    numpy_rng(seed, 'eval')\n")
    assert rule_hits(own_seed, source, tmp_path) == ["manual_seed()", "numpy_rng() of a derived seed", "default_rng()"]
