"""n-step backups (ncactl/nstep.py, option ``ddqn.n_step``): what is stored and what the target does with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ncactl.ddqn import td_targets, train_ddqn
from ncactl.nca import NCA
from ncactl.nstep import NStepAccumulator
from ncactl.pool import random_lattices
from ncactl.replay import ReplayMemory
from ncactl.specs import RunSpec, deep_merge
from tests.conftest import TINY

GAMMA = 0.9


def obs(t: int) -> np.ndarray:
    return np.full(2, float(t), np.float32)


def push(acc: NStepAccumulator, slot: int, t: int, reward: float, terminated=False, truncated=False):
    """Step t of slot ``slot``: obs(t) -> obs(t + 1) with action t % 2."""
    return acc.push(slot, obs(t), t % 2, reward, obs(t + 1), terminated, truncated)


def test_one_step_backups_are_the_transitions_themselves():
    acc = NStepAccumulator(1, GAMMA, 1)
    for t, (reward, terminated) in enumerate([(0.5, False), (-1.0, True)]):
        (b,) = push(acc, 0, t, reward, terminated)
        assert b.reward == reward and b.discount == GAMMA and b.done == terminated and b.action == t % 2
        assert np.array_equal(b.obs, obs(t)) and np.array_equal(b.next_obs, obs(t + 1))


def test_a_three_step_backup_sums_three_discounted_rewards_and_bootstraps_three_steps_on():
    acc = NStepAccumulator(3, GAMMA, 1)
    assert push(acc, 0, 0, 1.0) == [] and push(acc, 0, 1, 2.0) == []
    (b,) = push(acc, 0, 2, 4.0)
    assert b.reward == pytest.approx(1.0 + GAMMA * 2.0 + GAMMA ** 2 * 4.0)
    assert b.discount == pytest.approx(GAMMA ** 3) and not b.done
    assert np.array_equal(b.obs, obs(0)) and np.array_equal(b.next_obs, obs(3)) and b.action == 0
    (b,) = push(acc, 0, 3, 8.0)  # the window slides by one
    assert b.reward == pytest.approx(2.0 + GAMMA * 4.0 + GAMMA ** 2 * 8.0) and np.array_equal(b.obs, obs(1))


def test_termination_flushes_every_pending_step_without_bootstrap():
    acc = NStepAccumulator(3, GAMMA, 1)
    push(acc, 0, 0, 0.0)
    push(acc, 0, 1, 0.0)
    flushed = push(acc, 0, 2, -1.0, terminated=True)
    assert [b.done for b in flushed] == [True, True, True]
    assert [b.reward for b in flushed] == pytest.approx([-GAMMA ** 2, -GAMMA, -1.0])
    assert all(np.array_equal(b.next_obs, obs(3)) for b in flushed)
    assert push(acc, 0, 10, 0.0) == []  # the next episode starts with an empty queue


def test_truncation_flushes_with_a_bootstrap_from_the_last_observation():
    acc = NStepAccumulator(3, GAMMA, 1)
    push(acc, 0, 0, 1.0)
    flushed = push(acc, 0, 1, 1.0, truncated=True)
    assert [b.done for b in flushed] == [False, False]
    assert [b.discount for b in flushed] == pytest.approx([GAMMA ** 2, GAMMA])
    assert [b.reward for b in flushed] == pytest.approx([1.0 + GAMMA, 1.0])


def test_slots_accumulate_their_own_episodes():
    acc = NStepAccumulator(2, GAMMA, 2)
    assert push(acc, 0, 0, 1.0) == [] and push(acc, 1, 100, 5.0) == []
    (b,) = push(acc, 0, 1, 1.0)
    assert np.array_equal(b.obs, obs(0)) and np.array_equal(b.next_obs, obs(2))
    (b,) = push(acc, 1, 101, 5.0)
    assert b.reward == pytest.approx(5.0 + GAMMA * 5.0) and np.array_equal(b.obs, obs(100))


def test_the_target_bootstraps_with_each_transitions_own_discount():
    spec = RunSpec.model_validate(deep_merge(TINY, {"nca": {"fire_rate": 1.0}}))
    nca = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
    x = random_lattices(3, spec.nca, torch.Generator().manual_seed(1)).unsqueeze(1)
    next_obs = torch.rand(3, 1, 4, generator=torch.Generator().manual_seed(2))
    reward, done = torch.tensor([0.0, -0.5, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    discount = torch.tensor([GAMMA, GAMMA ** 3, GAMMA ** 2])
    per_row = td_targets(nca, nca, x, next_obs, reward, done, discount, 1, torch.Generator().manual_seed(3))
    for i in range(3):
        one = td_targets(nca, nca, x, next_obs, reward, done, float(discount[i]), 1, torch.Generator().manual_seed(3))
        assert torch.allclose(per_row[i], one[i])
    assert per_row[2] == reward[2]  # terminated: no bootstrap


def test_cartpole_backups_store_n_step_failure_returns(monkeypatch):
    """Under the failure reward a backup ending in a failure m <= n steps on holds -gamma^(m-1), discount gamma^m."""
    spec = RunSpec.model_validate(deep_merge(TINY, {"ddqn": {"n_step": 3, "reward": "failure", "steps": 60,
                                                             "env_pool": 2, "validate_every": 100}}))
    stored: list[tuple[float, bool, float]] = []
    add = ReplayMemory.add

    def spy(self, obs, action, r, next_obs, done, lattice=None, outcomes=None, discount=0.0, history=None):
        stored.append((r, done, discount))
        return add(self, obs, action, r, next_obs, done, lattice, outcomes, discount, history)

    monkeypatch.setattr(ReplayMemory, "add", spy)
    train_ddqn(spec, 0, NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0)).snapshot())
    gamma = spec.ddqn.gamma
    failing = [(r, d) for r, done, d in stored if done]
    living = [(r, d) for r, done, d in stored if not done]
    assert {round(d / gamma ** 3, 6) for r, d in living} <= {1.0} | {round(gamma ** -k, 6) for k in (1, 2)}
    assert all(r == 0.0 for r, _ in living)
    assert {round(np.log(d) / np.log(gamma)) for _, d in failing} == {1, 2, 3}
    assert all(r == pytest.approx(-d / gamma) for r, d in failing)


@pytest.mark.parametrize("ddqn", [{"backup": "all-actions"}, {"next_lattice": "after"}])
def test_n_step_refuses_the_backups_it_cannot_extend(ddqn):
    with pytest.raises(ValueError, match="n_step"):
        RunSpec.model_validate(deep_merge(TINY, {"ddqn": {"n_step": 3, **ddqn}}))
