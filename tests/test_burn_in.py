"""Tests for ncactl.burn_in and the loop's ``ddqn.burn_in`` option."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
import torch

from ncactl import ddqn
from ncactl.burn_in import SlotHistory, refresh_lattices
from ncactl.ddqn import train_ddqn
from ncactl.nca import build_nca, run_env_step
from ncactl.pool import random_lattices


def test_a_window_holds_the_last_m_observations_and_the_lattice_before_the_first():
    windows = SlotHistory(3, n_slots=2, obs_dim=2)
    lattice = [np.full((1, 2, 2), float(t), np.float32) for t in range(6)]  # lattice t preceded obs t
    obs = [np.array([t, -t], np.float32) for t in range(6)]
    got = [windows.window(0, lattice[t], obs[t]) for t in range(6)]
    start, (seen, count) = got[0]
    assert count == 0 and np.array_equal(start, lattice[0]) and not seen.any()
    start, (seen, count) = got[1]
    assert count == 1 and np.array_equal(start, lattice[0]) and np.array_equal(seen, [[0, 0], [0, 0], [0, 0]])
    start, (seen, count) = got[2]
    assert count == 2 and np.array_equal(start, lattice[0]) and np.array_equal(seen[1:], np.stack(obs[:2]))
    start, (seen, count) = got[4]
    assert count == 3 and np.array_equal(start, lattice[1]) and np.array_equal(seen, np.stack(obs[1:4]))
    start, (_, count) = windows.window(1, lattice[5], obs[5])
    assert count == 0 and np.array_equal(start, lattice[5])  # slots keep separate windows
    windows.end_episode(0)
    start, (seen, count) = windows.window(0, lattice[2], obs[2])
    assert count == 0 and np.array_equal(start, lattice[2]) and not seen.any()


def acted_episode(policy, spec, steps: int, seed: int) -> tuple[list[torch.Tensor], list[np.ndarray]]:
    """Lattices before each step [C, H, W] and the scaled observations [D] of one acted episode."""
    rng = np.random.default_rng(seed)
    x = random_lattices(1, spec.nca, torch.Generator().manual_seed(seed)).unsqueeze(1)
    befores, observations = [], []
    for _ in range(steps):
        obs = rng.uniform(-1, 1, size=policy.n_obs).astype(np.float32)
        befores.append(x[0, 0].clone())
        observations.append(obs)
        with torch.no_grad():
            x, _ = run_env_step(policy.stacked(), x, torch.from_numpy(obs).view(1, 1, -1), policy, torch.Generator())
    return befores, observations


def refreshed(policy, windows: list) -> torch.Tensor:
    start = torch.from_numpy(np.stack([np.asarray(w[0]) for w in windows]))
    history = torch.from_numpy(np.stack([w[1][0] for w in windows]))
    length = torch.tensor([w[1][1] for w in windows])
    return refresh_lattices(policy, start, history, length, torch.Generator().manual_seed(0))


def test_refreshing_with_the_acting_weights_rebuilds_the_acting_lattices_and_new_weights_change_them(make_spec):
    spec = make_spec({"nca": {"fire_rate": 1.0}})  # every cell updates: the run is deterministic
    policy = build_nca(spec, 0)
    befores, observations = acted_episode(policy, spec, 7, seed=3)
    windows = SlotHistory(3, 1, policy.n_obs)
    stored = [windows.window(0, b.numpy(), o) for b, o in zip(befores, observations, strict=True)]
    rebuilt = refreshed(policy, stored)
    for t, before in enumerate(befores):
        assert torch.allclose(rebuilt[t], before, atol=1e-5), t

    moved = build_nca(spec, 1)  # other weights: the same windows now build other lattices
    rebuilt = refreshed(moved, stored)
    assert torch.equal(rebuilt[0], befores[0])  # no observation before: the episode's fresh lattice
    assert all(not torch.allclose(rebuilt[t], befores[t], atol=1e-3) for t in range(1, 7))


def test_learning_sees_the_refreshed_lattices_every_step(make_spec, monkeypatch):
    spec = make_spec({"ddqn": {"lattice_regime": "persistent", "burn_in": 2, "steps": 5, "validate_every": 100}})
    refreshes, learned_on = [], []
    refresh, learn = ddqn.refresh_lattices, ddqn.learn

    def spy_refresh(policy, start, history, length, generator):
        out = refresh(policy, start, history, length, generator)
        assert history.shape == (spec.ddqn.batch, 2, policy.n_obs) and ((0 <= length) & (length <= 2)).all()
        refreshes.append(out)
        return out

    def spy_learn(policy, target, optimiser, pool, batch, stored, *args):
        learned_on.append(stored)
        return learn(policy, target, optimiser, pool, batch, stored, *args)

    monkeypatch.setattr(ddqn, "refresh_lattices", spy_refresh)
    monkeypatch.setattr(ddqn, "learn", spy_learn)
    train_ddqn(spec, 0, build_nca(spec, 0).snapshot())
    assert len(refreshes) == spec.ddqn.steps
    assert all(a is b for a, b in zip(refreshes, learned_on, strict=True))


def test_burn_in_needs_the_persistent_regime(make_spec):
    with pytest.raises(pydantic.ValidationError, match="burn_in needs lattice_regime: persistent"):
        make_spec({"ddqn": {"burn_in": 4}})
    assert make_spec({"ddqn": {"lattice_regime": "persistent", "burn_in": 4}}).ddqn.burn_in == 4
