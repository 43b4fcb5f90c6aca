"""Environments for control training: factory, environment pool, batched evaluation.

Implements the environment side of docs/method.md section 4 (the DDQN environment pool: sample a
stored start state, run K steps from it, put the reached state back, replace finished episodes by
fresh resets) and section 5 (evaluate a whole ES population at once on vectorised environments,
see also docs/design.md "Performance design").

- ``make_env``: a supported gymnasium id (its facts: :mod:`ncactl.env_facts`), truncated after
  ``max_steps``. CartPole-v1 is made with ``max_episode_steps=2000`` (gymnasium's default is 500).
- ``EnvPool``: CartPole keeps one gymnasium env and a stored state per slot (its state is
  settable); every other env keeps one live gymnasium instance per slot (Box2D state is not
  settable). Both give the same transitions for the same actions and reset seeds.
- ``make_batched_env``: ``n`` episodes stepped together without autoreset. CartPole uses a numpy
  step of gymnasium's own equations (same expression order, so results are bitwise equal);
  others step a list of gymnasium envs in a loop.
"""

from __future__ import annotations

from typing import Protocol

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.utils import seeding
from gymnasium.wrappers import TimeLimit

from ncactl.env_facts import BANDIT, CARTPOLE, DEFAULT_MAX_STEPS, env_info

_SEED_BOUND = 2**32  # reset seeds are drawn in [0, 2**32)


class ContextualBandit(gym.Env):
    """A one-step task that any working DDQN must learn: obs U[-1, 1]^4, reward 1 for action
    ``int(obs[0] > 0)`` and 0 otherwise, then the episode terminates (so Q* = r, gamma drops out).

    A test of the training loop, not of control: the greedy accuracy of a trained network
    should approach 1 within a few hundred optimisation steps.
    """

    observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs = self.np_random.uniform(-1.0, 1.0, 4).astype(np.float32)
        return self._obs.copy(), {}

    def step(self, action):
        reward = float(int(action) == int(self._obs[0] > 0))
        return self._obs.copy(), reward, True, False, {}


gym.register(id=BANDIT, entry_point=ContextualBandit)


def scale_observation(env_id: str, obs: np.ndarray) -> np.ndarray:
    """Divide observations by the env's ``obs_scale``.

    Args:
        env_id: a supported environment id.
        obs: [..., obs_dim] observations.

    Returns:
        float32 [..., obs_dim], roughly in [-1, 1].
    """
    return (np.asarray(obs, dtype=np.float32) / env_info(env_id).obs_scale).astype(np.float32)


def make_env(env_id: str, max_steps: int = DEFAULT_MAX_STEPS) -> gym.Env:
    """Make one gymnasium env of a supported id, truncated after ``max_steps`` steps."""
    env_info(env_id)
    return gym.make(env_id, max_episode_steps=max_steps)


def _draw_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(_SEED_BOUND))


def _time_limit(env: gym.Env) -> TimeLimit:
    wrapper = env
    while isinstance(wrapper, gym.Wrapper):
        if isinstance(wrapper, TimeLimit):
            return wrapper
        wrapper = wrapper.env
    raise ValueError("environment has no TimeLimit wrapper")


# ---------------------------------------------------------------------------------------------
# Environment pool (docs/method.md section 4)
# ---------------------------------------------------------------------------------------------


class EnvPool:
    """A pool of ``size`` environment states to start DDQN rollouts from.

    ``sample`` picks a slot at random; ``step`` advances that slot and keeps the reached state in
    it. When an episode ends (terminated or truncated) the slot is replaced by a fresh reset whose
    seed is drawn from ``rng``; ``step`` still returns the real final observation. So a caller
    running K steps from a sampled slot should stop early when an episode ends.

    Every random draw (slot choice, reset seeds) comes from ``rng`` in the same order on both
    implementations, so ``settable=True`` and ``settable=False`` give identical transitions.

    Args:
        env_id: a supported environment id.
        size: number of slots (P_env).
        max_steps: episode cap; a slot's step count is kept per slot.
        rng: numpy generator for slot choice and reset seeds.
        settable: True keeps one env and a stored state per slot (CartPole only); False keeps a
            live env per slot; None picks True where the state is settable (CartPole).
    """

    def __init__(
        self,
        env_id: str,
        size: int,
        max_steps: int,
        rng: np.random.Generator,
        *,
        settable: bool | None = None,
    ) -> None:
        if size < 1:
            raise ValueError(f"pool size must be >= 1, got {size}")
        info = env_info(env_id)
        if settable is None:
            settable = env_id == CARTPOLE
        if settable and env_id != CARTPOLE:
            raise ValueError(f"{env_id} state cannot be set; use settable=False")
        self.env_id = env_id
        self.size = size
        self.max_steps = max_steps
        self.settable = settable
        self._rng = rng
        self._obs = np.zeros((size, info.obs_dim), dtype=np.float32)
        if settable:
            self._env = make_env(env_id, max_steps)
            self._limit = _time_limit(self._env)
            self._states = np.zeros((size, 4), dtype=np.float64)
            self._elapsed = np.zeros(size, dtype=np.int64)
        else:
            self._envs = [make_env(env_id, max_steps) for _ in range(size)]
            # each live slot's episode so far, (reset seed, actions): what replays it (state_dict)
            self._episodes: list[tuple[int, list[int]]] = [(0, []) for _ in range(size)]
        for slot in range(size):
            self._reset(slot)

    def sample(self) -> tuple[int, np.ndarray]:
        """Pick a slot uniformly at random.

        Returns:
            (slot, obs): the slot index and a copy of its current observation, float32 [obs_dim].
        """
        slot = int(self._rng.integers(self.size))
        return slot, self._obs[slot].copy()

    def step(self, slot: int, action: int) -> tuple[np.ndarray, float, bool, bool]:
        """Advance slot ``slot`` by one step; reset it if the episode ended.

        Returns:
            (obs2, reward, terminated, truncated): obs2 is the observation reached by this step
            (float32 [obs_dim]), even when the slot has since been reset.
        """
        if self.settable:
            obs2, reward, terminated, truncated = self._step_settable(slot, int(action))
        else:
            obs2, reward, terminated, truncated, _ = self._envs[slot].step(int(action))
            self._episodes[slot][1].append(int(action))
        obs2 = np.asarray(obs2, dtype=np.float32)
        if terminated or truncated:
            self._reset(slot)
        else:
            self._obs[slot] = obs2
        return obs2.copy(), float(reward), bool(terminated), bool(truncated)

    def peek(self, slot: int, action: int) -> tuple[np.ndarray, float, bool]:
        """The step ``action`` would make from slot ``slot``, leaving the slot as it was (settable pools only).

        Returns:
            (obs2 float32 [obs_dim], reward, terminated): what :meth:`step` would return.
        """
        if not self.settable:
            raise ValueError("peek needs a settable pool (CartPole)")
        state, elapsed = self._states[slot].copy(), self._elapsed[slot]
        obs2, reward, terminated, _ = self._step_settable(slot, int(action))
        self._states[slot], self._elapsed[slot] = state, elapsed
        return np.asarray(obs2, dtype=np.float32), float(reward), bool(terminated)

    def state_dict(self) -> dict:
        """What restores the pool: every slot's observation and the slot / reset generator's state;
        a settable pool's states and step counts, a live pool's episodes so far (reset seed and
        actions: a live env's state, such as a Box2D world, cannot be copied, but it can be replayed)."""
        state = {"obs": self._obs.copy(), "rng": self._rng.bit_generator.state}
        if self.settable:
            return {**state, "states": self._states.copy(), "elapsed": self._elapsed.copy()}
        return {**state, "episodes": [(seed, list(actions)) for seed, actions in self._episodes]}

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict` (arrays numpy or tensors). A live pool replays each slot's episode
        and checks that it reaches the saved observation bit for bit (ValueError otherwise)."""
        self._obs[:] = np.asarray(state["obs"])
        self._rng.bit_generator.state = state["rng"]
        if self.settable:
            self._states[:], self._elapsed[:] = np.asarray(state["states"]), np.asarray(state["elapsed"])
            return
        for slot, (seed, actions) in enumerate(state["episodes"]):
            obs, _ = self._envs[slot].reset(seed=int(seed))
            for action in actions:
                obs, *_ = self._envs[slot].step(int(action))
            if np.asarray(obs, dtype=np.float32).tobytes() != self._obs[slot].tobytes():
                raise ValueError(f"replaying slot {slot} of the {self.env_id} pool did not reach its saved state")
            self._episodes[slot] = (int(seed), [int(a) for a in actions])

    def _step_settable(self, slot: int, action: int) -> tuple[np.ndarray, float, bool, bool]:
        core = self._env.unwrapped
        core.state = self._states[slot].copy()
        core.steps_beyond_terminated = None
        self._limit._elapsed_steps = int(self._elapsed[slot])
        obs2, reward, terminated, truncated, _ = self._env.step(action)
        self._states[slot] = core.state
        self._elapsed[slot] = self._limit._elapsed_steps
        return obs2, reward, terminated, truncated

    def _reset(self, slot: int) -> None:
        seed = _draw_seed(self._rng)
        if self.settable:
            obs, _ = self._env.reset(seed=seed)
            self._states[slot] = self._env.unwrapped.state
            self._elapsed[slot] = 0
        else:
            obs, _ = self._envs[slot].reset(seed=seed)
            self._episodes[slot] = (seed, [])
        self._obs[slot] = obs

    def close(self) -> None:
        """Close the underlying gymnasium envs."""
        for env in [self._env] if self.settable else self._envs:
            env.close()


# ---------------------------------------------------------------------------------------------
# Batched evaluation without autoreset (docs/method.md section 5, docs/design.md performance)
# ---------------------------------------------------------------------------------------------


class BatchedEnv(Protocol):
    """``n`` episodes stepped together; a finished episode stays finished (no autoreset).

    Attributes:
        n: number of episodes.
        alive: bool [n], True while the episode runs.
        score: float64 [n], steps survived (CartPole) or episode return (others).
        length: int64 [n], steps taken.
        terminated: bool [n], True where the episode ended by termination (not by the cap).
    """

    n: int
    alive: np.ndarray
    score: np.ndarray
    length: np.ndarray
    terminated: np.ndarray

    def reset(self, seeds: list[int] | np.ndarray) -> np.ndarray:
        """Reset episode i with ``seeds[i]``; returns obs float32 [n, obs_dim]."""
        ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step every episode; returns (obs [n, obs_dim] f32, reward [n] f32, done [n] bool).

        Finished episodes keep their final observation, get reward 0 and stay done; their
        actions are ignored.
        """
        ...

    def close(self) -> None: ...


def make_batched_env(
    env_id: str, n: int, max_steps: int = DEFAULT_MAX_STEPS, *, native: bool = True
) -> BatchedEnv:
    """Make ``n`` batched episodes of ``env_id`` capped at ``max_steps`` steps.

    Args:
        env_id: a supported environment id.
        n: number of episodes stepped together.
        max_steps: episode cap.
        native: for CartPole, use the numpy batched step (True) or a loop over gymnasium envs.
    """
    env_info(env_id)
    if env_id == CARTPOLE and native:
        return BatchedCartPole(n, max_steps)
    return BatchedGymEnv(env_id, n, max_steps)


class _Episodes:
    """The per-episode bookkeeping of both batched envs: ``alive``, ``terminated``, ``length``,
    ``score`` [n] (see ``BatchedEnv``)."""

    def __init__(self, n: int, max_steps: int) -> None:
        self.n = n
        self.max_steps = max_steps
        self.alive = np.zeros(n, dtype=bool)
        self.terminated = np.zeros(n, dtype=bool)
        self.length = np.zeros(n, dtype=np.int64)
        self.score = np.zeros(n, dtype=np.float64)

    def _begin(self, seeds: list[int] | np.ndarray) -> list[int]:
        """Check that there is one seed per episode and start every episode at step 0.

        Returns:
            the seeds as ints [n].
        """
        seeds = [int(s) for s in seeds]
        if len(seeds) != self.n:
            raise ValueError(f"expected {self.n} seeds, got {len(seeds)}")
        self.alive[:] = True
        self.terminated[:] = False
        self.length[:] = 0
        self.score[:] = 0.0
        return seeds


class BatchedCartPole(_Episodes):
    """CartPole-v1 for ``n`` episodes in numpy; bitwise equal to gymnasium's ``CartPoleEnv``.

    The step repeats ``CartPoleEnv.step``'s expressions in the same order on float64 arrays
    [n] (Euler integrator, the default), and a reset with seed ``s`` draws the initial state from
    gymnasium's ``seeding.np_random(s)`` exactly as ``gym.make("CartPole-v1").reset(seed=s)``.
    See ``BatchedEnv`` for the attributes.
    """

    def __init__(self, n: int, max_steps: int = DEFAULT_MAX_STEPS) -> None:
        super().__init__(n, max_steps)
        ref = CartPoleEnv()
        if ref.kinematics_integrator != "euler":
            raise ValueError("BatchedCartPole implements the Euler integrator only")
        self._gravity = ref.gravity
        self._masspole = ref.masspole
        self._total_mass = ref.total_mass
        self._length = ref.length
        self._polemass_length = ref.polemass_length
        self._force_mag = ref.force_mag
        self._tau = ref.tau
        self._theta_threshold = ref.theta_threshold_radians
        self._x_threshold = ref.x_threshold
        ref.close()
        self._state = np.zeros((4, n), dtype=np.float64)  # rows: x, x_dot, theta, theta_dot

    def reset(self, seeds: list[int] | np.ndarray) -> np.ndarray:
        """Reset episode i with ``seeds[i]``; returns obs float32 [n, 4]."""
        for i, seed in enumerate(self._begin(seeds)):
            self._state[:, i] = seeding.np_random(seed)[0].uniform(-0.05, 0.05, size=(4,))
        return self._state.T.astype(np.float32)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step all episodes with actions int [n] in {0, 1}; see ``BatchedEnv.step``."""
        actions = np.asarray(actions)
        if actions.shape != (self.n,):
            raise ValueError(f"expected actions of shape ({self.n},), got {actions.shape}")
        x, x_dot, theta, theta_dot = self._state
        force = np.where(actions == 1, self._force_mag, -self._force_mag)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self._polemass_length * np.square(theta_dot) * sintheta) / self._total_mass
        thetaacc = (self._gravity * sintheta - costheta * temp) / (
            self._length * (4.0 / 3.0 - self._masspole * np.square(costheta) / self._total_mass)
        )
        xacc = temp - self._polemass_length * thetaacc * costheta / self._total_mass
        new_state = np.stack(
            (
                x + self._tau * x_dot,
                x_dot + self._tau * xacc,
                theta + self._tau * theta_dot,
                theta_dot + self._tau * thetaacc,
            )
        )
        was_alive = self.alive.copy()
        if was_alive.all():
            self._state = new_state
        else:
            self._state = np.where(was_alive, new_state, self._state)
        x, theta = new_state[0], new_state[2]
        fell = (
            (x < -self._x_threshold)
            | (x > self._x_threshold)
            | (theta < -self._theta_threshold)
            | (theta > self._theta_threshold)
        )
        self.length += was_alive
        self.terminated |= was_alive & fell
        self.alive &= ~fell & (self.length < self.max_steps)
        self.score = self.length.astype(np.float64)
        reward = was_alive.astype(np.float32)
        return self._state.T.astype(np.float32), reward, ~self.alive

    def close(self) -> None:
        """Nothing to release (kept for the ``BatchedEnv`` interface)."""


class BatchedGymEnv(_Episodes):
    """``n`` gymnasium envs stepped in a loop; finished ones are frozen (no autoreset).

    Works for any supported id; used for LunarLander, whose Box2D state cannot be batched.
    See ``BatchedEnv`` for the attributes.
    """

    def __init__(self, env_id: str, n: int, max_steps: int = DEFAULT_MAX_STEPS) -> None:
        super().__init__(n, max_steps)
        self.env_id = env_id
        self._envs = [make_env(env_id, max_steps) for _ in range(n)]
        self._obs = np.zeros((n, env_info(env_id).obs_dim), dtype=np.float32)

    def reset(self, seeds: list[int] | np.ndarray) -> np.ndarray:
        """Reset env i with ``seeds[i]``; returns obs float32 [n, obs_dim]."""
        for i, (env, seed) in enumerate(zip(self._envs, self._begin(seeds), strict=True)):
            self._obs[i] = env.reset(seed=seed)[0]
        return self._obs.copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Step the running envs with actions int [n]; see ``BatchedEnv.step``."""
        actions = np.asarray(actions)
        if actions.shape != (self.n,):
            raise ValueError(f"expected actions of shape ({self.n},), got {actions.shape}")
        reward = np.zeros(self.n, dtype=np.float32)
        for i in np.flatnonzero(self.alive):
            obs, r, terminated, truncated, _ = self._envs[i].step(int(actions[i]))
            self._obs[i] = obs
            reward[i] = r
            self.score[i] += float(r)
            self.length[i] += 1
            self.terminated[i] = terminated
            self.alive[i] = not (terminated or truncated)
        return self._obs.copy(), reward, ~self.alive

    def close(self) -> None:
        """Close the gymnasium envs."""
        for env in self._envs:
            env.close()
