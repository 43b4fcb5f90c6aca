"""Evaluation episodes: an episode's score depends on its own seed, never on its batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ncactl import evaluate
from ncactl.evaluate import Condition, run_episodes
from ncactl.nca import NCA, stack_params
from ncactl.seeding import EpisodeStreams, episode_seeds, numpy_rng


def _random_nca(spec, seed: int = 0) -> NCA:
    """A tiny NCA whose every weight is random (a fresh one is the identity and scores alike)."""
    nca = NCA(spec.nca, 4, 2, torch.Generator().manual_seed(seed))
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for param in nca.params.values():
            param.add_(0.3 * torch.randn(param.shape, generator=generator))
    return nca


@pytest.mark.parametrize("condition", ["clean", "noisy-update", "damage"])
def test_an_episode_scores_the_same_alone_and_in_batches_of_3_and_8(tiny_spec, monkeypatch, condition) -> None:
    """Issue 23, defect 3: one env seed scored 386, 1321 or 1282 depending on its batch."""
    monkeypatch.setattr(evaluate, "DAMAGE_PERIOD", 2)  # damage within the short episodes of a random NCA
    nca = _random_nca(tiny_spec)
    seeds = episode_seeds(numpy_rng(0, "eval"), 8, evaluation=True)

    def play(chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        result = run_episodes(nca.stacked(), nca, "CartPole-v1", chosen.reshape(-1, 1), 200, Condition(condition))
        return result.score[:, 0], result.length[:, 0]

    eight = play(seeds)
    assert len(set(eight[0].tolist())) > 1, "the episodes must differ for the comparison to mean anything"
    for start, size in ((0, 1), (5, 1), (0, 3), (4, 3)):  # alone and in batches of 3 (first and later seeds)
        score, length = play(seeds[start:start + size])
        np.testing.assert_array_equal(score, eight[0][start:start + size])
        np.testing.assert_array_equal(length, eight[1][start:start + size])
    reordered = play(seeds[::-1])  # another batch order: each seed keeps its own score
    np.testing.assert_array_equal(reordered[0], eight[0][::-1])


def test_a_population_member_meets_the_draws_it_would_meet_alone(tiny_spec) -> None:
    ncas = [_random_nca(tiny_spec, seed) for seed in (3, 4, 5)]
    population = stack_params([{k: v.detach() for k, v in n.params.items()} for n in ncas])
    seeds = episode_seeds(numpy_rng(2, "eval"), 2, evaluation=True)
    together = run_episodes(population, ncas[0], "CartPole-v1", np.repeat(seeds[:, None], 3, axis=1), 200)
    for k, nca in enumerate(ncas):
        alone = run_episodes(nca.stacked(), nca, "CartPole-v1", seeds.reshape(-1, 1), 200)
        np.testing.assert_array_equal(alone.score[:, 0], together.score[:, k])


def test_episode_streams_give_each_row_its_own_stream_across_blocks_and_removals() -> None:
    seeds = np.array([7, 8, 9])
    streams, alone = EpisodeStreams(seeds), EpisodeStreams(seeds[2:])
    sizes = [5, EpisodeStreams.block - 3, 11]  # the second draw crosses a block boundary
    for size in sizes[:2]:
        torch.testing.assert_close(streams.rand((3, 1, size))[2], alone.rand((1, 1, size))[0], rtol=0, atol=0)
    streams.keep(torch.tensor([2, 0]))  # episode 8 finished; the others go on in a new order
    torch.testing.assert_close(streams.rand((1, 2, sizes[2]))[0, 0], alone.rand((1, sizes[2]))[0], rtol=0, atol=0)
    assert not torch.equal(EpisodeStreams([7]).rand((1, 64)), EpisodeStreams([70]).rand((1, 64)))
    with pytest.raises(ValueError, match="episodes"):
        streams.rand((3, 4))


@pytest.mark.parametrize("members", [1, 3])
def test_overflow_ends_an_episode_once_its_lattice_leaves_the_threshold(tiny_spec, members) -> None:
    """``overflow_ends``: a threshold no lattice reaches changes nothing; one every lattice passes
    ends each episode before its first step; in between, episodes end no later than without it."""
    ncas = [_random_nca(tiny_spec, seed) for seed in range(members)]
    params = stack_params([{k: v.detach() for k, v in n.params.items()} for n in ncas])
    seeds = np.repeat(episode_seeds(numpy_rng(4, "eval"), 4, evaluation=True)[:, None], members, axis=1)

    def play(threshold):
        return run_episodes(params, ncas[0], "CartPole-v1", seeds, 200, overflow_ends=threshold)

    free = play(None)
    np.testing.assert_array_equal(play(1e30).length, free.length)
    assert (play(1e-12).length == 0).all()
    cut = play(0.5)
    assert (cut.length <= free.length).all()
    assert (cut.length < free.length).any(), "the threshold must bite for the test to mean anything"


def test_end_causes_read_the_final_observation() -> None:
    from ncactl.env_facts import end_causes
    final = np.array([[2.5, 0, 0.01, 0], [-2.41, 0, 0.3, 0], [0.1, 0, -0.22, 0], [2.5, 0, 0.0, 0]])
    terminated = np.array([True, True, True, False])
    assert end_causes("CartPole-v1", final, terminated).tolist() == ["cart", "cart", "pole", "cap"]
    assert end_causes("LunarLander-v3", np.zeros((2, 8)), np.array([True, False])).tolist() == ["ended", "cap"]


def test_each_episode_reports_how_it_ended(tiny_spec) -> None:
    """Scored episodes say whether the cap, the cart or the pole ended them, as the environment does."""
    nca = _random_nca(tiny_spec)
    seeds = episode_seeds(numpy_rng(0, "eval"), 8, evaluation=True)
    cap = 40
    result = run_episodes(nca.stacked(), nca, "CartPole-v1", seeds.reshape(-1, 1), cap)
    end, length = result.end[:, 0], result.length[:, 0]
    assert set(end) <= {"cap", "cart", "pole"}
    np.testing.assert_array_equal(end == "cap", length == cap)
    assert (end != "cap").any(), "a random NCA drops the pole in some of its episodes"
    capped = run_episodes(nca.stacked(), nca, "CartPole-v1", seeds.reshape(-1, 1), 3)
    assert (capped.end == "cap").all() and (capped.length == 3).all()
