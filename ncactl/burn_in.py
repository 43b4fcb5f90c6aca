"""Burn-in of replayed lattices in the persistent regime (ours; option ``ddqn.burn_in``, docs/training-loop.md).

In the persistent regime a transition's stored lattice was made by the weights of the moment it
was collected; by the time it is replayed those weights have moved on. With burn-in m, a
transition stores instead the lattice that preceded the observation m steps earlier in its
episode (the episode's fresh starting lattice when fewer than m came before) together with the
h <= m observations in between. Before learning, the current weights re-run those h observations
from that lattice, as R2D2 (Kapturowski et al. 2019) refreshes a recurrent state, so the learning
pass sees the lattice today's controller would have built. Where the episode began within the
window the refreshed lattice is exactly today's: the fresh starting lattice owes nothing to old weights.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import Tensor

from ncactl.nca import NCA, run_env_step
from ncactl.seeding import RandomSource


class SlotHistory:
    """Per environment-pool slot, the last m steps of its current episode: (lattice before obs [C, H, W], obs [D])."""

    def __init__(self, m: int, n_slots: int, obs_dim: int):
        self.m, self.obs_dim = m, obs_dim
        self._steps = [deque() for _ in range(n_slots)]

    def window(self, slot: int, before: np.ndarray, obs: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, int]]:
        """Record the slot's step (``before`` [C, H, W], scaled ``obs`` [D]) and return what a
        transition from ``obs`` stores: (the lattice the window starts from [C, H, W],
        (the h observations before ``obs`` right-aligned in [m, D] with zeros before them, h))."""
        steps = self._steps[slot]
        start = steps[0][0] if steps else before
        history = np.zeros((self.m, self.obs_dim), np.float32)
        for k, (_, seen) in enumerate(steps):
            history[self.m - len(steps) + k] = seen
        length = len(steps)
        steps.append((before, obs))
        if len(steps) > self.m:
            steps.popleft()
        return start, (history, length)

    def end_episode(self, slot: int) -> None:
        """The slot's next episode starts on a fresh lattice with no history."""
        self._steps[slot].clear()

    def state_dict(self) -> dict:
        return {"steps": [list(steps) for steps in self._steps]}

    def load_state_dict(self, state: dict) -> None:
        self._steps = [deque((np.asarray(before), np.asarray(obs)) for before, obs in steps)
                       for steps in state["steps"]]


def refresh_lattices(policy: NCA, start: Tensor, history: Tensor, length: Tensor,
                     generator: RandomSource) -> Tensor:
    """Re-run each transition's stored observations through the current weights (no gradient).

    Args:
        start: [B, C, H, W] the lattices the windows start from; history: [B, m, D] observations,
            right-aligned; length: long [B] observations in each window (h <= m).
    Returns:
        [B, C, H, W] the lattices that precede each transition's observation under today's weights.
    """
    m = history.shape[1]
    x, params = start.unsqueeze(1), policy.stacked()
    with torch.no_grad():
        for k in range(m):
            active = k >= m - length  # [B]: the window has reached its observations
            if not bool(active.any()):
                continue
            stepped, _ = run_env_step(params, x, history[:, k].unsqueeze(1), policy, generator)
            x = torch.where(active.view(-1, 1, 1, 1, 1), stepped, x)
    return x[:, 0]
