"""The DDQN loop learns, and its lattice regimes store and write back what they say (docs/method.md section 4).

Learning is checked on ``ContextualBandit-v0``, a one-step task (reward 1 for action
``obs_0 > 0``): Q* = r, so a loop that works must reach a greedy accuracy near 1 in a few hundred
steps, for the mlp control and for a tiny NCA alike.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ncactl import ddqn
from ncactl.ddqn import learning_lattices, train_ddqn
from ncactl.env_facts import CARTPOLE_X_LIMIT, ENV_INFO
from ncactl.envs import EnvPool
from ncactl.nca import NCA, run_env_step
from ncactl.pool import LatticePool, random_lattices
from ncactl.replay import ReplayMemory
from ncactl.specs import RunSpec, deep_merge
from tests.conftest import TINY
from tests.test_ddqn import cartpole_step

BANDIT = {"env": {"id": "ContextualBandit-v0", "max_steps": 1}, "pretrain": {"method": "none"},
          "ddqn": {"steps": 300, "batch": 32, "lattices": 1, "lattice_pool": 64, "early_memory": 64,
                   "memory": 2000, "eps_steps": 150, "validate_every": 10000, "validate_episodes": 2}}


def bandit_spec(overrides: dict) -> RunSpec:
    return RunSpec.model_validate(deep_merge(deep_merge(TINY, BANDIT), overrides))


def fresh(spec: RunSpec, seed: int = 0) -> dict[str, torch.Tensor]:
    return NCA(spec.nca, 4, 2, torch.Generator().manual_seed(seed)).snapshot()


def greedy_accuracy(spec: RunSpec, state: dict, n: int = 512) -> float:
    """Share of n random contexts, each on a fresh lattice, where the greedy action is the rewarded one."""
    nca = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
    nca.params.load_state_dict(state)
    g = torch.Generator().manual_seed(123)
    obs = torch.rand(n, 4, generator=g) * 2 - 1
    with torch.no_grad():
        _, q = run_env_step(nca.stacked(), random_lattices(n, spec.nca, g).unsqueeze(1), obs.unsqueeze(1), nca, g)
    return float((q[:, 0].argmax(-1) == (obs[:, 0] > 0).long()).float().mean())


@pytest.mark.parametrize("network", [
    {"nca": {"network": "mlp"}, "ddqn": {"steps": 200}},
    # 8 NCA steps: the 6x6 lattice's output cell is 2 cells from obs_0's input cell at fire rate 0.5
    {"nca": {"steps": 8}, "ddqn": {"lattice_regime": "acting"}},
    {"nca": {"steps": 8}, "ddqn": {"lattice_regime": "acting", "advantage_learning": 0.9}},
], ids=["mlp", "tiny-nca", "tiny-nca-advantage-learning"])
def test_ddqn_learns_a_contextual_bandit(network):
    spec = bandit_spec(network)
    start = fresh(spec)
    assert greedy_accuracy(spec, start) < 0.75  # not solved before training
    result = train_ddqn(spec, 0, start)
    assert greedy_accuracy(spec, result.state) > 0.9


def test_the_mlp_control_has_the_stated_size_and_ignores_the_lattice(make_spec):
    spec = make_spec({"nca": {"network": "mlp"}, "pretrain": {"method": "none"}})
    nca = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
    assert nca.n_parameters() == 4 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2 == 4610
    obs = torch.rand(5, 1, 4)
    x = random_lattices(5, spec.nca, torch.Generator().manual_seed(1)).unsqueeze(1)
    after, q = run_env_step(nca.stacked(), x, obs, nca, torch.Generator())
    assert torch.equal(after, x) and q.shape == (5, 1, 2)
    other = random_lattices(5, spec.nca, torch.Generator().manual_seed(2)).unsqueeze(1)
    assert torch.equal(run_env_step(nca.stacked(), other, obs, nca, torch.Generator())[1], q)
    h = torch.relu(obs[:, 0] @ nca.params["mlp_w1"].T + nca.params["mlp_b1"])
    h = torch.relu(h @ nca.params["mlp_w2"].T + nca.params["mlp_b2"])
    assert torch.allclose(q[:, 0], h @ nca.params["mlp_w3"].T + nca.params["mlp_b3"], atol=1e-6)


def test_the_mlp_cannot_be_pre_trained(make_spec):
    with pytest.raises(ValueError, match="mlp network has no lattice"):
        make_spec({"nca": {"network": "mlp"}, "pretrain": {"method": "implicit"}})


# ----------------------------------------------------------------------------- lattice regimes

def spy_put_backs(monkeypatch) -> list[tuple[int, int]]:
    """Record (pool size, rows written) of every LatticePool.put_back."""
    calls: list[tuple[int, int]] = []
    original = LatticePool.put_back

    def spy(self, index, lattices):
        calls.append((len(self), int(index.numel())))
        return original(self, index, lattices)

    monkeypatch.setattr(LatticePool, "put_back", spy)
    return calls


@pytest.mark.parametrize("regime, learning_rows_written", [("pool", True), ("acting", False), ("persistent", False)])
def test_which_lattices_each_regime_writes_back(make_spec, monkeypatch, regime, learning_rows_written):
    spec = make_spec({"ddqn": {"lattice_regime": regime, "steps": 5, "validate_every": 100}})
    d = spec.ddqn
    calls = spy_put_backs(monkeypatch)
    train_ddqn(spec, 0, fresh(spec))
    to_main = [rows for size, rows in calls if size == d.lattice_pool]
    assert (d.batch * d.lattices in to_main) == learning_rows_written
    assert to_main.count(1) >= d.steps  # every act writes its acting lattice to the pool
    to_slots = [rows for size, rows in calls if size == d.env_pool]
    assert len(to_slots) == (len(to_main) if regime == "persistent" else 0)


def test_persistent_lattices_follow_their_episode_and_are_stored_with_each_transition(make_spec, monkeypatch):
    """Each slot's lattice carries over from one act to the next until its episode ends, then starts
    fresh; every transition stores the lattice that was fed together with its observation."""
    spec = make_spec({"env": {"max_steps": 8},
                      "ddqn": {"lattice_regime": "persistent", "env_pool": 2, "steps": 30, "validate_every": 100}})
    events: list[tuple] = []
    sample, step, add = EnvPool.sample, EnvPool.step, ReplayMemory.add
    env_step = ddqn.run_env_step

    def spy_sample(self):
        slot, obs = sample(self)
        events.append(("slot", slot))
        return slot, obs

    def spy_step(self, slot, action):
        out = step(self, slot, action)
        events.append(("ended", out[2] or out[3]))
        return out

    def spy_add(self, obs, action, reward, next_obs, done, lattice=None, outcomes=None, discount=0.0, history=None):
        events.append(("stored", lattice.copy(), obs.copy()))
        return add(self, obs, action, reward, next_obs, done, lattice, outcomes, discount, history)

    def spy_run(params, x, obs, nca, generator, update_noise=0.0):
        out = env_step(params, x, obs, nca, generator, update_noise)
        if x.shape[0] == 1 and params["hidden_w"].shape[0] == 1 and not torch.is_grad_enabled():
            events.append(("acted", x[0, 0].clone(), obs[0, 0].clone(), out[0][0, 0].clone()))
        return out

    monkeypatch.setattr(EnvPool, "sample", spy_sample)
    monkeypatch.setattr(EnvPool, "step", spy_step)
    monkeypatch.setattr(ReplayMemory, "add", spy_add)
    monkeypatch.setattr(ddqn, "run_env_step", spy_run)
    train_ddqn(spec, 0, fresh(spec))

    last: dict[int, torch.Tensor | None] = {0: None, 1: None}  # lattice each slot's next step must start from
    slot, checked, fresh_starts = None, 0, 0
    acted = None
    for event in events:
        if event[0] == "slot":
            slot = event[1]
        elif event[0] == "acted":
            acted = event
            start = event[1]
            if last[slot] is None:
                assert start.abs().max() <= spec.nca.init_range  # a fresh lattice at an episode's start
                fresh_starts += 1
            else:
                assert torch.equal(start, last[slot])
                checked += 1
            last[slot] = event[3]
        elif event[0] == "stored":
            assert np.array_equal(event[1], acted[1].numpy()) and np.allclose(event[2], acted[2].numpy())
        elif event[0] == "ended" and event[1]:
            last[slot] = None
    assert checked > 20 and fresh_starts > 2  # both continuations and episode ends occurred


def test_learning_batch_pairs_each_stored_lattice_with_pool_configurations(make_spec):
    d = make_spec({"ddqn": {"lattice_regime": "persistent", "batch": 3, "lattices": 3, "fresh_lattices": 1}}).ddqn
    spec = make_spec()
    pool = LatticePool(16, spec.nca, torch.Generator().manual_seed(0))
    stored = random_lattices(3, spec.nca, torch.Generator().manual_seed(1)).numpy() + 7.0
    index, x = learning_lattices(pool, stored, d)
    assert x.shape == (9, *stored.shape[1:]) and index.shape == (6,)
    for b in range(3):
        assert torch.equal(x[3 * b], torch.from_numpy(stored[b]))  # lattice 0: the one that preceded s
        assert (x[3 * b + 1:3 * b + 3] < 7.0 - spec.nca.init_range).all()  # the others: from the pool
    index, x = learning_lattices(pool, None, make_spec().ddqn)
    assert x.shape[0] == make_spec().ddqn.batch * make_spec().ddqn.lattices


@pytest.mark.parametrize("starts", [30, 100])  # 100 exceeds the memory's 60 slots: it must not stall
def test_learning_starts_after_that_many_transitions(make_spec, monkeypatch, starts):
    spec = make_spec({"ddqn": {"learning_starts": starts, "steps": 2, "validate_every": 100}})
    added: list[int] = []
    add = ReplayMemory.add

    def count(self, *args, **kwargs):
        added.append(1)
        return add(self, *args, **kwargs)

    monkeypatch.setattr(ReplayMemory, "add", count)
    before_first_step: list[int] = []
    train_ddqn(spec, 0, fresh(spec), log=lambda step, values: before_first_step.append(len(added)))
    assert spec.ddqn.early_memory + spec.ddqn.memory == 60
    assert starts <= before_first_step[0] - 1 <= starts + spec.ddqn.env_steps  # plus the first step's act


@pytest.mark.parametrize("reward", ["env", "failure", "failure-centred"])
def test_the_failure_reward_is_minus_one_on_termination_and_zero_otherwise(make_spec, monkeypatch, reward):
    """failure-centred adds -(1 - gamma) sin^2(pi x / 4.8) on living steps, x the cart position reached."""
    spec = make_spec({"ddqn": {"reward": reward, "steps": 60, "env_pool": 2, "validate_every": 100}})
    stored: list[tuple[float, bool, float]] = []
    add = ReplayMemory.add

    def spy(self, obs, action, r, next_obs, done, lattice=None, outcomes=None, discount=0.0, history=None):
        stored.append((r, done, float(next_obs[0]) * CARTPOLE_X_LIMIT))  # next_obs is scaled by x / 2.4
        return add(self, obs, action, r, next_obs, done, lattice, outcomes, discount, history)

    monkeypatch.setattr(ReplayMemory, "add", spy)
    train_ddqn(spec, 0, fresh(spec))
    terminal = [r for r, done, _ in stored if done]
    living = [(r, x) for r, done, x in stored if not done]
    assert terminal and living  # random early CartPole play both survives and fails
    if reward == "env":
        assert set(terminal) == {r for r, _ in living} == {1.0}
    elif reward == "failure":
        assert set(terminal) == {-1.0} and {r for r, _ in living} == {0.0}
    else:
        assert set(terminal) == {-1.0}
        expected = [-(1 - spec.ddqn.gamma) * np.sin(np.pi * x / 4.8) ** 2 for _, x in living]
        assert np.allclose([r for r, _ in living], expected, rtol=1e-5, atol=1e-9)
        assert min(r for r, _ in living) < 0.0  # the cart moved off centre


@pytest.mark.parametrize("reward", ["failure", "failure-centred"])
def test_the_failure_reward_is_only_for_cartpole(make_spec, reward):
    with pytest.raises(ValueError, match="CartPole"):
        RunSpec.model_validate(deep_merge(TINY, {"env": {"id": "LunarLander-v3"}, "ddqn": {"reward": reward}}))


def test_the_all_actions_backup_stores_every_actions_outcome_from_the_observation(make_spec, monkeypatch):
    """The taken action's outcome is the stored transition; the other's is one physics step from obs."""
    spec = make_spec({"ddqn": {"backup": "all-actions", "gap_weight": 10.0, "reward": "failure-centred",
                               "steps": 40, "env_pool": 2, "validate_every": 100}})
    stored: list[tuple] = []
    add = ReplayMemory.add

    def spy(self, obs, action, r, next_obs, done, lattice=None, outcomes=None, discount=0.0, history=None):
        stored.append((np.array(obs), action, r, np.array(next_obs), done, tuple(np.array(o) for o in outcomes)))
        return add(self, obs, action, r, next_obs, done, lattice, outcomes, discount, history)

    monkeypatch.setattr(ReplayMemory, "add", spy)
    train_ddqn(spec, 0, fresh(spec))
    scale = ENV_INFO["CartPole-v1"].obs_scale.astype(np.float64)
    assert len(stored) > spec.ddqn.steps
    for obs, action, r, next_obs, done, (next_all, reward_all, done_all) in stored:
        assert next_all.shape == (2, 4) and reward_all.shape == done_all.shape == (2,)
        np.testing.assert_array_equal(next_all[action], next_obs)
        assert reward_all[action] == np.float32(r) and done_all[action] == float(done)
        physics, fell = cartpole_step(obs * scale, 1 - action)
        np.testing.assert_allclose(next_all[1 - action] * scale, physics, atol=1e-4)
        assert done_all[1 - action] == float(fell)


def test_all_action_targets_are_eq8_for_each_actions_outcome(make_spec):
    """On deterministic lattices (fire rate 1) each action's Q* is td_targets on that action's next obs."""
    spec = make_spec({"nca": {"fire_rate": 1.0}})
    policy = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(0))
    target = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(1))
    b, n, g = 3, 2, torch.Generator().manual_seed(2)
    start = random_lattices(b * n, spec.nca, g).unsqueeze(1)
    next_obs = torch.rand(b, 2, 4, generator=g) - 0.5
    reward, done = -torch.rand(b, 2, generator=g), torch.tensor([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
    q_star = ddqn.all_action_targets(policy, target, start, (next_obs, reward, done), 0.9, n, g)
    for a in range(2):
        alone = ddqn.td_targets(policy, target, start, next_obs[:, a].repeat_interleave(n, 0).unsqueeze(1),
                                reward[:, a], done[:, a], 0.9, n, g)
        torch.testing.assert_close(q_star[:, a], alone, rtol=1e-5, atol=1e-6)
    assert q_star[0, 1] == reward[0, 1] and q_star[2, 0] == reward[2, 0]  # no bootstrap after a failure


def test_all_action_loss_splits_value_and_gap():
    q_s = torch.tensor([[[0.2, -0.1], [0.0, 0.3]]])  # [B=1, N=2, A=2]
    q_star = torch.tensor([[0.1, 0.0]])
    mse = ((q_s - q_star.unsqueeze(1)) ** 2).mean(dim=-1).mean(dim=0).sum()
    torch.testing.assert_close(ddqn.all_action_loss(q_s, q_star, 1.0), mse)
    # by hand, gap_weight 4: lattice 0 value error 0, gap errors +-0.1; lattice 1 value error 0.1, gaps -+0.2
    torch.testing.assert_close(ddqn.all_action_loss(q_s, q_star, 4.0), torch.tensor(4 * 0.01 + 0.01 + 4 * 0.04))
    shifted = q_s + torch.tensor([0.05, -0.05])  # a gap change, the mean kept: invisible at gap_weight 0
    torch.testing.assert_close(ddqn.all_action_loss(shifted, q_star, 0.0), ddqn.all_action_loss(q_s, q_star, 0.0))


@pytest.mark.parametrize("ddqn_fields", [{"gap_weight": 2.0}, {"backup": "all-actions", "advantage_learning": 0.5},
                                         {"backup": "all-actions", "td_loss": "huber"}])
def test_gap_weight_and_all_actions_reject_what_they_cannot_combine(ddqn_fields):
    with pytest.raises(ValueError):
        RunSpec.model_validate(deep_merge(TINY, {"ddqn": ddqn_fields}))


def test_the_all_actions_backup_is_only_for_cartpole():
    with pytest.raises(ValueError, match="settable"):
        RunSpec.model_validate(deep_merge(TINY, {"env": {"id": "LunarLander-v3"}, "ddqn": {"backup": "all-actions"}}))
