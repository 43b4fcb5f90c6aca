"""Tests for ncactl.envs: factory, environment pool paths, batched evaluation."""

import gymnasium as gym
import numpy as np
import pytest

from ncactl.env_facts import CARTPOLE, ENV_INFO, LUNARLANDER
from ncactl.envs import (
    BatchedCartPole,
    BatchedGymEnv,
    EnvPool,
    make_batched_env,
    make_env,
    scale_observation,
)


def balancing_actions(obs: np.ndarray, rng: np.random.Generator, noise: np.ndarray) -> np.ndarray:
    """CartPole controller that keeps the pole up, with per-episode random-action rate [n]."""
    greedy = (obs[:, 2] + 0.5 * obs[:, 3] + 0.05 * obs[:, 0] + 0.1 * obs[:, 1] > 0).astype(int)
    random = rng.integers(0, 2, size=len(obs))
    return np.where(rng.random(len(obs)) < noise, random, greedy)


# --- factory and ENV_INFO ---------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [CARTPOLE, LUNARLANDER])
def test_env_info_matches_gymnasium(env_id):
    info = ENV_INFO[env_id]
    env = make_env(env_id)
    assert env.observation_space.shape == (info.obs_dim,)
    assert env.action_space.n == info.n_actions
    assert env.spec.max_episode_steps == 2000 == info.max_steps
    assert info.obs_scale.shape == (info.obs_dim,) and (info.obs_scale > 0).all()
    assert info.success_low < info.success_high
    env.close()


def test_lunarlander_has_four_actions_and_thresholds():
    assert ENV_INFO[LUNARLANDER].n_actions == 4
    assert (ENV_INFO[LUNARLANDER].success_low, ENV_INFO[LUNARLANDER].success_high) == (100, 200)
    assert (ENV_INFO[CARTPOLE].success_low, ENV_INFO[CARTPOLE].success_high) == (150, 500)


def test_make_env_respects_max_steps():
    env = make_env(CARTPOLE, max_steps=7)
    env.reset(seed=0)
    truncated = [env.step(i % 2)[3] for i in range(7)]
    assert truncated == [False] * 6 + [True]


def test_unknown_env_id_is_a_clear_value_error():
    with pytest.raises(ValueError, match="unknown environment 'Pendulum-v1'.*CartPole-v1"):
        make_env("Pendulum-v1")
    with pytest.raises(ValueError, match="unknown environment"):
        make_batched_env("Acrobot-v1", 2, 10)
    with pytest.raises(ValueError, match="unknown environment"):
        EnvPool("Acrobot-v1", 2, 10, np.random.default_rng(0))


def test_scaled_cartpole_observations_lie_roughly_in_unit_range():
    rng = np.random.default_rng(0)
    env = make_batched_env(CARTPOLE, 64)
    obs = [env.reset(rng.integers(0, 2**32, size=64))]
    while env.alive.any():
        obs.append(env.step(rng.integers(0, 2, size=64))[0][env.alive])
    scaled = np.abs(scale_observation(CARTPOLE, np.concatenate(obs)))
    assert scaled.dtype == np.float32
    q99 = np.quantile(scaled, 0.99, axis=0)
    assert (q99 > 0.05).all() and (q99 < 1.0).all()
    assert scaled.max() < 1.5


# --- environment pool ---------------------------------------------------------------------------


def run_pool(pool: EnvPool, n_rollouts: int, k: int, policy_rng: np.random.Generator):
    """Run K-step rollouts from sampled slots; returns the list of all transitions."""
    transitions = []
    for _ in range(n_rollouts):
        slot, obs = pool.sample()
        for _ in range(k):
            action = int(policy_rng.integers(pool_n_actions(pool)))
            obs2, reward, terminated, truncated = pool.step(slot, action)
            transitions.append((slot, obs, action, obs2, reward, terminated, truncated))
            if terminated or truncated:
                break
            obs = obs2
    return transitions


def pool_n_actions(pool: EnvPool) -> int:
    return ENV_INFO[pool.env_id].n_actions


def test_cartpole_pool_set_state_equals_live_instances():
    kwargs = dict(env_id=CARTPOLE, size=6, max_steps=25)
    settable = EnvPool(**kwargs, rng=np.random.default_rng(3))
    live = EnvPool(**kwargs, rng=np.random.default_rng(3), settable=False)
    assert settable.settable and not live.settable
    a = run_pool(settable, 600, 2, np.random.default_rng(4))
    b = run_pool(live, 600, 2, np.random.default_rng(4))
    assert len(a) == len(b)
    for ta, tb in zip(a, b, strict=True):
        assert ta[0] == tb[0] and ta[2] == tb[2] and ta[4:] == tb[4:]
        np.testing.assert_array_equal(ta[1], tb[1])
        np.testing.assert_array_equal(ta[3], tb[3])
    assert any(t[5] for t in a) and any(t[6] for t in a), "need both episode ends"


def test_cartpole_pool_keeps_a_step_count_per_slot():
    # A balancing policy on max_steps=30 makes slots truncate; interleaving slots would break
    # the count if the TimeLimit step counter were not restored per slot.
    pool = EnvPool(CARTPOLE, 4, 30, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    steps = np.zeros(4, dtype=int)
    n_truncated = 0
    for _ in range(1000):
        slot, obs = pool.sample()
        action = int(balancing_actions(obs[None], rng, np.array([0.05]))[0])
        obs2, reward, terminated, truncated = pool.step(slot, action)
        steps[slot] += 1
        assert reward == 1.0
        assert truncated == (steps[slot] == 30)
        if terminated or truncated:
            steps[slot] = 0
            n_truncated += truncated
            assert np.abs(pool._obs[slot]).max() <= 0.05  # a fresh reset
        else:
            np.testing.assert_array_equal(pool._obs[slot], obs2)
    assert n_truncated > 5


def test_peek_returns_the_step_and_leaves_the_slot_as_it_was():
    pool = EnvPool(CARTPOLE, 3, 40, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    peeked = 0
    for _ in range(300):
        slot, obs = pool.sample()
        action = int(rng.integers(2))
        other = pool.peek(slot, 1 - action)
        seen = pool.peek(slot, action)
        np.testing.assert_array_equal(pool._obs[slot], obs)  # the slot has not moved
        obs2, reward, terminated, truncated = pool.step(slot, action)
        np.testing.assert_array_equal(seen[0], obs2)
        assert seen[1:] == (reward, terminated)
        assert not np.array_equal(other[0], obs2)  # the other force moves the cart differently
        peeked += 1
    assert peeked == 300
    with pytest.raises(ValueError, match="settable"):
        EnvPool(CARTPOLE, 2, 40, np.random.default_rng(0), settable=False).peek(0, 0)


def test_cartpole_pool_transitions_follow_gymnasium_physics():
    pool = EnvPool(CARTPOLE, 3, 2000, np.random.default_rng(5))
    ref = make_env(CARTPOLE).unwrapped
    ref.reset(seed=0)
    rng = np.random.default_rng(6)
    for _ in range(300):
        slot, obs = pool.sample()
        action = int(rng.integers(2))
        ref.state = pool._states[slot].copy()
        ref.steps_beyond_terminated = None
        expected = ref.step(action)[0]
        obs2 = pool.step(slot, action)[0]
        np.testing.assert_array_equal(obs2, expected)


def test_pool_resets_are_seeded_from_rng():
    a = EnvPool(CARTPOLE, 5, 2000, np.random.default_rng(0))
    b = EnvPool(CARTPOLE, 5, 2000, np.random.default_rng(0))
    c = EnvPool(CARTPOLE, 5, 2000, np.random.default_rng(1))
    np.testing.assert_array_equal(a._obs, b._obs)
    assert not np.array_equal(a._obs, c._obs)
    assert len({tuple(o) for o in a._obs}) == 5


def test_lunarlander_pool_uses_live_instances():
    with pytest.raises(ValueError, match="cannot be set"):
        EnvPool(LUNARLANDER, 2, 100, np.random.default_rng(0), settable=True)
    runs = []
    for _ in range(2):
        pool = EnvPool(LUNARLANDER, 3, 2000, np.random.default_rng(7))
        assert not pool.settable and len(pool._envs) == 3
        runs.append(run_pool(pool, 150, 2, np.random.default_rng(8)))
        pool.close()
    assert len(runs[0]) == len(runs[1])
    ended = 0
    for ta, tb in zip(*runs, strict=True):
        assert ta[1].dtype == np.float32 and ta[1].shape == (8,)
        np.testing.assert_array_equal(ta[3], tb[3])
        assert ta[4:] == tb[4:]
        ended += ta[5] or ta[6]
    assert ended >= 1, "random LunarLander episodes end within ~100 steps"


def test_lunarlander_pool_replaces_finished_episode_by_reset():
    pool = EnvPool(LUNARLANDER, 1, 2000, np.random.default_rng(9))
    rng = np.random.default_rng(10)
    for _ in range(2000):
        slot, _ = pool.sample()
        *_, terminated, truncated = pool.step(slot, int(rng.integers(4)))
        if terminated or truncated:
            break
    else:
        pytest.fail("random LunarLander episode did not end")
    fresh = pool._obs[0]
    assert fresh[1] > 1.3 and fresh[6] == 0 and fresh[7] == 0  # lander back at the top


# --- batched evaluation -------------------------------------------------------------------------


def test_batched_cartpole_reset_equals_gymnasium_reset():
    seeds = [0, 1, 42, 2**31, 2**32 - 1]
    env = make_batched_env(CARTPOLE, len(seeds))
    assert isinstance(env, BatchedCartPole)
    obs = env.reset(seeds)
    expected = np.stack([gym.make(CARTPOLE).reset(seed=s)[0] for s in seeds])
    assert obs.dtype == np.float32 and obs.shape == (5, 4)
    np.testing.assert_array_equal(obs, expected)
    with pytest.raises(ValueError, match="expected 5 seeds"):
        env.reset([1, 2])


@pytest.mark.parametrize("max_steps", [2000, 60])
def test_batched_cartpole_equals_single_gymnasium_envs(max_steps):
    n = 24
    rng = np.random.default_rng(11)
    seeds = rng.integers(0, 2**32, size=n)
    noise = np.linspace(0.0, 0.6, n)  # episodes end at different times; low noise survives
    batched = make_batched_env(CARTPOLE, n, max_steps)
    refs = [make_env(CARTPOLE, max_steps) for _ in range(n)]
    obs = batched.reset(seeds)
    ref_obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(refs, seeds, strict=True)])
    np.testing.assert_array_equal(obs, ref_obs)
    ref_done = np.zeros(n, dtype=bool)
    ref_len = np.zeros(n, dtype=int)
    for _ in range(max_steps):
        actions = balancing_actions(ref_obs, rng, noise)
        ref_reward = np.zeros(n, dtype=np.float32)
        for i in np.flatnonzero(~ref_done):
            ref_obs[i], ref_reward[i], terminated, truncated, _ = refs[i].step(int(actions[i]))
            ref_len[i] += 1
            ref_done[i] = terminated or truncated
        obs, reward, done = batched.step(actions)
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(done, ref_done)
        np.testing.assert_array_equal(reward, ref_reward)
        np.testing.assert_array_equal(batched.alive, ~ref_done)
        np.testing.assert_array_equal(batched.length, ref_len)
    assert ref_done.all()
    np.testing.assert_array_equal(batched.score, ref_len)
    assert (ref_len == max_steps).sum() >= 2, "some episodes must hit the cap"
    assert len(np.unique(ref_len[ref_len < max_steps])) >= 3, "need several early finishes"
    np.testing.assert_array_equal(batched.terminated, ref_len < max_steps)


def test_batched_cartpole_finished_episodes_stay_frozen():
    env = make_batched_env(CARTPOLE, 3, 2000)
    env.reset([0, 1, 2])
    actions = np.array([1, 1, 0])
    final = np.zeros((3, 4), dtype=np.float32)
    while env.alive.any():
        was_alive = env.alive.copy()
        obs, reward, done = env.step(actions)
        final[was_alive & done] = obs[was_alive & done]
        assert (reward[~was_alive] == 0).all() and (reward[was_alive] == 1).all()
    length = env.length.copy()
    assert len(set(length)) > 1, "episodes should finish at different times"
    for _ in range(5):
        obs, reward, done = env.step(actions)
        np.testing.assert_array_equal(obs, final)
        assert done.all() and (reward == 0).all()
    np.testing.assert_array_equal(env.length, length)


@pytest.mark.parametrize("env_id", [LUNARLANDER, CARTPOLE])
def test_batched_gym_env_equals_single_envs(env_id):
    n, max_steps = 3, 300
    info = ENV_INFO[env_id]
    batched = make_batched_env(env_id, n, max_steps, native=False)
    assert isinstance(batched, BatchedGymEnv)
    seeds = [5, 6, 7]
    refs = [make_env(env_id, max_steps) for _ in range(n)]
    ref_obs = np.stack([e.reset(seed=s)[0] for e, s in zip(refs, seeds, strict=True)])
    np.testing.assert_array_equal(batched.reset(seeds), ref_obs)
    rng = np.random.default_rng(12)
    ref_done = np.zeros(n, dtype=bool)
    ref_return = np.zeros(n)
    while not ref_done.all():
        was_done = ref_done.copy()
        actions = rng.integers(0, info.n_actions, size=n)
        for i in np.flatnonzero(~ref_done):
            ref_obs[i], r, terminated, truncated, _ = refs[i].step(int(actions[i]))
            ref_return[i] += r
            ref_done[i] = terminated or truncated
        obs, reward, done = batched.step(actions)
        np.testing.assert_array_equal(obs, ref_obs)
        np.testing.assert_array_equal(done, ref_done)
        assert (reward[was_done] == 0).all()
    np.testing.assert_allclose(batched.score, ref_return, rtol=1e-12)
    before = batched.score.copy()
    _, reward, done = batched.step(np.zeros(n, dtype=int))
    assert done.all() and (reward == 0).all()
    np.testing.assert_array_equal(batched.score, before)
    batched.close()
