"""Replay memory with an early memory (docs/method.md section 4).

The first ``early_size`` transitions are kept for good in the early memory; later ones go to a
ring-buffer main memory. Each batch draws ``round(early_fraction * batch)`` transitions from the
early memory and the rest from the main one (all from whichever is non-empty while the other is).
"""

from __future__ import annotations

import numpy as np


class ReplayMemory:
    """Transitions (obs, action, reward, next_obs, done) as preallocated numpy arrays.

    With ``lattice_shape`` (C, H, W) every transition also keeps the lattice that preceded its
    observation (the persistent lattice regime, docs/method.md section 4), allocated up to the capacity
    actually used. With ``burn_in`` m as well, that lattice is the one a burn-in window starts from,
    and the window's observations are kept beside it (:mod:`ncactl.burn_in`).
    """

    def __init__(self, obs_dim: int, early_size: int, main_size: int, early_fraction: float,
                 lattice_shape: tuple[int, int, int] | None = None, n_actions: int | None = None,
                 burn_in: int = 0):
        self.early_size, self.main_size, self.early_fraction = early_size, main_size, early_fraction
        capacity = early_size + main_size
        self.lattice = np.zeros((capacity, *lattice_shape), np.float32) if lattice_shape else None
        # with burn_in: each window's observations [m, D] (right-aligned) and how many it holds
        self.history = np.zeros((capacity, burn_in, obs_dim), np.float32) if burn_in else None
        self.history_len = np.zeros(capacity, np.int64) if burn_in else None
        # with n_actions: every action's outcome from obs (the all-actions backup)
        self.outcomes = None if n_actions is None else (np.zeros((capacity, n_actions, obs_dim), np.float32),
                                                        np.zeros((capacity, n_actions), np.float32),
                                                        np.zeros((capacity, n_actions), np.float32))
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)  # gamma^m of an m-step backup (ncactl.nstep)
        self.n_early = 0
        self.n_main = 0
        self.n_added = 0  # transitions ever added, including those the ring buffer has dropped
        self._main_cursor = 0

    def __len__(self) -> int:
        return self.n_early + self.n_main

    _ARRAYS = ("obs", "next_obs", "action", "reward", "done", "discount")

    def _used(self) -> int:
        """Rows in use: the early memory's, then (once it is full) the main memory's."""
        return self.early_size + self.n_main if self.n_main else self.n_early

    def state_dict(self) -> dict:
        """The rows in use of every array (lattices and outcomes included) and the counters."""
        used = self._used()
        arrays = {name: getattr(self, name)[:used].copy() for name in self._ARRAYS}
        if self.lattice is not None:
            arrays["lattice"] = self.lattice[:used].copy()
        if self.outcomes is not None:
            arrays["outcomes"] = [a[:used].copy() for a in self.outcomes]
        if self.history is not None:
            arrays["history"], arrays["history_len"] = self.history[:used].copy(), self.history_len[:used].copy()
        return {"arrays": arrays, "n_early": self.n_early, "n_main": self.n_main, "n_added": self.n_added,
                "main_cursor": self._main_cursor}

    def load_state_dict(self, state: dict) -> None:
        """Load :meth:`state_dict`'s rows (numpy arrays or tensors) into a memory of the same sizes."""
        self.n_early, self.n_main, self.n_added = state["n_early"], state["n_main"], state["n_added"]
        self._main_cursor = state["main_cursor"]
        used, arrays = self._used(), state["arrays"]
        for name in self._ARRAYS:
            getattr(self, name)[:used] = np.asarray(arrays[name])
        if self.lattice is not None:
            self.lattice[:used] = np.asarray(arrays["lattice"])
        if self.outcomes is not None:
            for stored, saved in zip(self.outcomes, arrays["outcomes"], strict=True):
                stored[:used] = np.asarray(saved)
        if self.history is not None:
            self.history[:used], self.history_len[:used] = np.asarray(arrays["history"]), np.asarray(arrays["history_len"])

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, done: bool,
            lattice: np.ndarray | None = None, outcomes: tuple[np.ndarray, ...] | None = None,
            discount: float = 0.0, history: tuple[np.ndarray, int] | None = None) -> None:
        """Store one transition; ``done`` means terminated (no bootstrap), not truncated.

        ``lattice`` [C, H, W]: the lattice before ``obs`` was processed (memories with a lattice_shape),
        or with burn-in the one before the window's first observation; ``history``: the window's
        (observations [m, D], count) (memories with burn_in).
        ``outcomes``: (next_obs [A, D], reward [A], done [A]) of every action from ``obs`` (memories
        with n_actions). ``discount``: the bootstrap's gamma^m (kept for n-step backups; unread otherwise).
        """
        self.n_added += 1
        if self.n_early < self.early_size:
            slot = self.n_early
            self.n_early += 1
        else:
            slot = self.early_size + self._main_cursor
            self._main_cursor = (self._main_cursor + 1) % self.main_size
            self.n_main = min(self.n_main + 1, self.main_size)
        self.obs[slot], self.action[slot], self.reward[slot] = obs, action, reward
        self.next_obs[slot], self.done[slot], self.discount[slot] = next_obs, float(done), discount
        if self.lattice is not None:
            self.lattice[slot] = lattice
        if self.outcomes is not None:
            for stored, value in zip(self.outcomes, outcomes, strict=True):
                stored[slot] = value
        if self.history is not None:
            self.history[slot], self.history_len[slot] = history

    def sample_index(self, batch: int, rng: np.random.Generator) -> np.ndarray:
        """Indices [batch] of a batch: the early share first, then the main share."""
        n_early = int(round(self.early_fraction * batch))
        if self.n_main == 0:
            n_early = batch
        elif self.n_early == 0:
            n_early = 0
        early = rng.integers(0, self.n_early, size=n_early) if n_early else np.zeros(0, np.int64)
        main = self.early_size + rng.integers(0, self.n_main, size=batch - n_early)
        return np.concatenate([early, main]).astype(np.int64)

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """(obs [B, D], action [B], reward [B], next_obs [B, D], done [B])."""
        return self.take(self.sample_index(batch, rng))

    def take(self, i: np.ndarray) -> tuple[np.ndarray, ...]:
        """The transitions at indices ``i`` [B]: (obs [B, D], action [B], reward [B], next_obs [B, D], done [B])."""
        return self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.done[i]
