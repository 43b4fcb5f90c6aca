"""n-step returns for the replay memory (ours; docs/method.md section 4, option ``ddqn.n_step``).

Eq. 8 backs a transition up by one step: ``r + gamma * Q(s')``. With ``n_step`` n the stored
transition is ``(s_t, a_t, R, s_{t+m}, done, gamma^m)`` with ``R = sum_{k<m} gamma^k r_{t+k}`` and
m = n, or fewer where the episode ended first: a terminated episode flushes every pending
transition with ``done`` (no bootstrap), a truncated one with a bootstrap from its last observation.
So a failure reaches the action n steps before it in one backup instead of n. The actions after
``a_t`` are the behaviour policy's (epsilon-greedy, possibly older weights), the usual bias of
n-step Q-learning (Rainbow's choice, uncorrected); n = 1 is eq. 8 and stores exactly what the
one-step loop stored.

Transitions are accumulated per environment-pool slot, because the pool interleaves its episodes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Backup:
    """One replay transition as stored: obs and next_obs [D] (scaled); lattice [C, H, W] (with burn-in
    the tuple ``(lattice, (observations [m, D], count))`` of :meth:`ncactl.burn_in.SlotHistory.window`)
    and outcomes (the all-actions backup's, from obs) carried along unchanged, or None."""
    obs: np.ndarray
    action: int
    reward: float
    next_obs: np.ndarray
    done: bool
    discount: float
    lattice: np.ndarray | tuple | None
    outcomes: tuple[np.ndarray, ...] | None


class NStepAccumulator:
    """Per-slot queues of the last n steps; :meth:`push` returns the transitions that are complete."""

    def __init__(self, n: int, gamma: float, n_slots: int):
        if n < 1:
            raise ValueError(f"n_step must be at least 1, got {n}")
        self.n, self.gamma = n, gamma
        self._pending = [deque() for _ in range(n_slots)]

    def state_dict(self) -> dict:
        """The pending steps of every slot: (obs, action, reward, lattice, outcomes) each."""
        return {"pending": [list(queue) for queue in self._pending]}

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict`'s steps (their arrays numpy or tensors)."""
        def arrays(value):
            if value is None or isinstance(value, int | float):
                return value
            if isinstance(value, tuple | list):
                return tuple(arrays(v) for v in value)
            return np.asarray(value)
        self._pending = [deque(tuple(arrays(part) for part in entry) for entry in queue) for queue in state["pending"]]

    def push(self, slot: int, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray,
             terminated: bool, truncated: bool, lattice: np.ndarray | tuple | None = None,
             outcomes: tuple[np.ndarray, ...] | None = None) -> list[Backup]:
        """Add slot ``slot``'s step ``(obs, action, reward, next_obs)``; return the completed backups, oldest first."""
        queue = self._pending[slot]
        queue.append((obs, action, reward, lattice, outcomes))
        if terminated or truncated:
            done = []
            while queue:
                done.append(self._backup(queue, next_obs, terminated))
                queue.popleft()
            return done
        if len(queue) == self.n:
            backup = self._backup(queue, next_obs, False)
            queue.popleft()
            return [backup]
        return []

    def _backup(self, queue: deque, next_obs: np.ndarray, terminated: bool) -> Backup:
        ret = 0.0
        for k, (_, _, reward, _, _) in enumerate(queue):
            ret += self.gamma ** k * reward
        obs, action, _, lattice, outcomes = queue[0]
        return Backup(obs, action, ret, next_obs, terminated, self.gamma ** len(queue), lattice, outcomes)
