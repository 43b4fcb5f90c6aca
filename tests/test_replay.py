"""Tests for ncactl.replay: early memory, ring-buffer main memory, the early share of a batch."""

from __future__ import annotations

import numpy as np
import pytest

from ncactl.replay import ReplayMemory


def fill(memory: ReplayMemory, n: int, start: int = 0) -> None:
    """Add transitions numbered start..start+n-1; transition k has obs = [k, -k], reward k."""
    for k in range(start, start + n):
        memory.add(np.array([k, -k], np.float32), k % 3, float(k),
                   np.array([k + 1, -k - 1], np.float32), k % 5 == 0)


def stored_ids(memory: ReplayMemory, index: np.ndarray) -> np.ndarray:
    return memory.reward[index].astype(int)


def test_fields_round_trip():
    memory = ReplayMemory(2, early_size=3, main_size=4, early_fraction=0.5)
    fill(memory, 5)
    assert len(memory) == 5
    obs, action, reward, next_obs, done = memory.sample(8, np.random.default_rng(0))
    k = reward.astype(int)
    assert np.array_equal(obs, np.stack([k, -k], 1).astype(np.float32))
    assert np.array_equal(next_obs, obs + np.array([1, -1], np.float32))
    assert np.array_equal(action, k % 3)
    assert np.array_equal(done, (k % 5 == 0).astype(np.float32))
    assert obs.dtype == np.float32 and action.dtype == np.int64


def test_early_memory_keeps_the_first_transitions_forever():
    memory = ReplayMemory(2, early_size=10, main_size=7, early_fraction=0.25)
    fill(memory, 10)
    assert (memory.n_early, memory.n_main) == (10, 0)
    fill(memory, 200, start=10)  # wraps the main memory many times
    assert memory.n_early == 10 and memory.n_main == 7 and len(memory) == 17
    assert np.array_equal(memory.reward[:10].astype(int), np.arange(10))
    assert np.array_equal(memory.obs[:10, 0], np.arange(10, dtype=np.float32))


def test_main_memory_is_a_ring_buffer_holding_the_latest():
    memory = ReplayMemory(2, early_size=3, main_size=5, early_fraction=0.0)
    fill(memory, 3 + 5)
    assert sorted(stored_ids(memory, np.arange(3, 8))) == [3, 4, 5, 6, 7]
    fill(memory, 2, start=8)  # 8 and 9 overwrite the two oldest main entries, 3 and 4
    assert stored_ids(memory, np.arange(3, 8)).tolist() == [8, 9, 5, 6, 7]
    fill(memory, 13, start=10)  # 23 transitions in all: main holds the latest five
    assert sorted(stored_ids(memory, np.arange(3, 8))) == list(range(18, 23))
    assert memory.n_main == 5


def test_only_the_early_memory_is_sampled_until_the_main_one_has_data():
    memory = ReplayMemory(2, early_size=10, main_size=20, early_fraction=0.25)
    fill(memory, 6)
    rng = np.random.default_rng(0)
    for _ in range(50):
        index = memory.sample_index(8, rng)
        assert len(index) == 8 and (index < 6).all()


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.25, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("batch", [4, 7, 32])
def test_early_share_is_exactly_round_fraction_times_batch(fraction, batch):
    memory = ReplayMemory(2, early_size=10, main_size=40, early_fraction=fraction)
    fill(memory, 10 + 25)
    rng = np.random.default_rng(1)
    want = int(round(fraction * batch))
    seen = set()
    for _ in range(200):
        index = memory.sample_index(batch, rng)
        assert len(index) == batch
        early = index < 10
        assert early.sum() == want
        assert ((index >= 10) & (index < 10 + 25)).sum() == batch - want  # only filled main slots
        seen.update(index.tolist())
    # over many batches every filled slot of the share(s) in use is drawn
    expected = (set(range(10)) if want else set()) | (set(range(10, 35)) if want < batch else set())
    assert seen == expected


def test_sample_is_reproducible_from_the_generator():
    memory = ReplayMemory(2, early_size=5, main_size=10, early_fraction=0.5)
    fill(memory, 12)
    a = memory.sample_index(6, np.random.default_rng(7))
    b = memory.sample_index(6, np.random.default_rng(7))
    c = memory.sample_index(6, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
