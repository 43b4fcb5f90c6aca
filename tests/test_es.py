"""The (mu+lambda)-ES: operators on hand-checkable populations, elitism, batched fitness, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ncactl import records
from ncactl.es import (
    ElitistES,
    Population,
    initial_population,
    layerwise_crossover,
    mutate,
    next_generation,
    train_es,
    truncation_select,
)
from ncactl.evaluate import run_episodes
from ncactl.nca import NCA, stack_params
from ncactl.specs import EnvSpec, ESSpec, NCASpec, RunSpec

torch.set_num_threads(1)

TINY_NCA = NCASpec(height=6, width=6, channels=6, steps=4, perception_width=8, hidden_width=8,
                   pre_process_width=4)


def _population(size: int, seed: int, n_tensors: int = 10, sigma: float = 0.2, p: float = 0.05) -> Population:
    generator = torch.Generator().manual_seed(seed)
    shapes = [(3,), (2, 4), (5,), (1, 3, 3), (6,), (2, 2), (4,), (3, 2), (1,), (7,)][:n_tensors]
    params = {f"t{j}": torch.randn(size, *shape, generator=generator) for j, shape in enumerate(shapes)}
    return Population(params, torch.full((size, n_tensors), sigma), torch.full((size, n_tensors), p))


def _random_nca(seed: int, spec: NCASpec = TINY_NCA) -> NCA:
    """A random NCA whose zero-initialised last layers are random too, so it is no identity."""
    generator = torch.Generator().manual_seed(seed)
    nca = NCA(spec, 4, 2, generator)
    with torch.no_grad():
        for name, param in nca.params.items():
            if name.startswith(("update_", "readout_")):
                param.copy_(torch.randn(param.shape, generator=generator) * 0.3)
    return nca


def test_truncation_select_keeps_the_best_with_stable_ties():
    fitness = torch.tensor([1.0, 5.0, 3.0, 5.0, float("nan"), 3.0])
    assert truncation_select(fitness, 4).tolist() == [1, 3, 2, 5]
    assert truncation_select(np.array([0.0, 0.0, 0.0]), 2).tolist() == [0, 1]


@pytest.mark.parametrize("rule", ["lognormal", "literal"])
def test_mutation_changes_only_chosen_tensors_and_keeps_strategy_parameters_valid(rule):
    spec = ESSpec(mu=4, tensor_fraction=0.2, p0=0.5, rule=rule)
    population = _population(64, seed=0, p=0.5)
    mutated = mutate(population, spec, torch.Generator().manual_seed(1))
    assert (mutated.sigma > 0).all()
    assert ((mutated.p >= 0) & (mutated.p <= 1)).all()
    changed_strategy = (mutated.sigma != population.sigma) | (mutated.p != population.p)
    assert (changed_strategy.sum(dim=1) == 2).all()  # round(0.2 * 10) tensors per individual
    for j, (name, before) in enumerate(population.params.items()):
        after = mutated.params[name]
        for i in range(len(population)):
            if not changed_strategy[i, j]:
                assert torch.equal(after[i], before[i])
                assert mutated.sigma[i, j] == population.sigma[i, j] and mutated.p[i, j] == population.p[i, j]
    assert any(not torch.equal(mutated.params[k], v) for k, v in population.params.items())
    if rule == "literal":  # the additive rule never lowers p, and mostly pushes it to 1 at once
        assert (mutated.p >= population.p).all()
        assert (mutated.p[changed_strategy] == 1.0).float().mean() > 0.5


def test_mutation_picks_at_least_one_tensor_and_mutates_about_p_of_its_entries():
    spec = ESSpec(mu=4, tensor_fraction=0.01, p0=0.3)
    population = Population({"w": torch.zeros(200, 1000)}, torch.full((200, 1), 0.1), torch.full((200, 1), 0.3))
    mutated = mutate(population, spec, torch.Generator().manual_seed(2))
    assert ((mutated.sigma != 0.1).all())  # the only tensor is always chosen
    share = (mutated.params["w"] != 0).float().mean(dim=1)
    assert torch.allclose(share, mutated.p[:, 0], atol=0.07)


def test_self_adaptation_is_lognormal_without_drift():
    spec = ESSpec(mu=4, tensor_fraction=1.0)
    population = _population(4000, seed=3, sigma=0.2, p=0.05)
    mutated = mutate(population, spec, torch.Generator().manual_seed(4))
    log_ratio = torch.log(mutated.sigma / population.sigma)
    # tau'^2 + tau^2 = 1/(2n) + 1/(2 sqrt n) for n = 10 tensors
    assert abs(float(log_ratio.mean())) < 0.02
    assert abs(float(log_ratio.var()) - (1 / 20 + 1 / (2 * 10 ** 0.5))) < 0.02


def test_crossover_children_hold_whole_complementary_parent_tensors():
    parent_a, parent_b = _population(50, seed=5, sigma=0.1, p=0.2), _population(50, seed=6, sigma=0.3, p=0.4)
    child_1, child_2 = layerwise_crossover(parent_a, parent_b, torch.Generator().manual_seed(7))
    from_a_seen = []
    for j, name in enumerate(parent_a.params):
        a, b, c1, c2 = parent_a.params[name], parent_b.params[name], child_1.params[name], child_2.params[name]
        for k in range(len(parent_a)):
            from_a = torch.equal(c1[k], a[k])
            assert from_a or torch.equal(c1[k], b[k])
            assert torch.equal(c2[k], b[k] if from_a else a[k])
            assert child_1.sigma[k, j] == (0.1 if from_a else 0.3) and child_2.sigma[k, j] == (0.3 if from_a else 0.1)
            assert child_1.p[k, j] == parent_a.p[k, j] if from_a else child_1.p[k, j] == parent_b.p[k, j]
            from_a_seen.append(from_a)
    assert 0.4 < np.mean(from_a_seen) < 0.6  # a fair coin


def test_next_generation_is_parents_plus_children():
    spec = ESSpec(mu=4)
    population = _population(8, seed=8)
    fitness = torch.arange(8.0)
    nxt = next_generation(population, fitness, spec, torch.Generator().manual_seed(9))
    assert len(nxt) == 8
    parents = {tuple(nxt.params["t0"][i].tolist()) for i in range(4)}
    assert parents == {tuple(population.params["t0"][i].tolist()) for i in (4, 5, 6, 7)}


def _quadratic(target: dict[str, torch.Tensor]):
    """Fitness of a population [P, ...]: minus the distance to ``target``, no environment at all."""
    def fitness(params: dict[str, torch.Tensor]) -> torch.Tensor:
        return -torch.sqrt(sum((v - target[k]).square().flatten(1).sum(dim=1) for k, v in params.items()))
    return fitness


def test_ask_tell_by_hand_improves_a_quadratic_and_never_loses_the_best():
    spec = ESSpec(mu=6, sigma0=0.3, p0=0.5, tensor_fraction=0.3)
    one = {k: v[0] for k, v in _population(1, seed=10).params.items()}
    optimiser = ElitistES(initial_population(one, 12, spec), spec, torch.Generator().manual_seed(11))
    fitness_of = _quadratic({k: torch.full(v.shape, 1.0) for k, v in one.items()})
    bests = []
    for _ in range(25):
        population = optimiser.ask()
        assert len(population) == 12 and optimiser.ask() is population  # asking twice breeds nothing
        assert optimiser.generation == len(bests)
        bests.append(float(optimiser.tell(fitness_of(population.params)).max()))
    assert all(b >= a for a, b in zip(bests, bests[1:], strict=False))  # the elite survives
    assert bests[-1] > bests[0] + 0.5


def test_tell_rejects_a_fitness_of_the_wrong_length_or_before_ask():
    spec = ESSpec(mu=2)
    optimiser = ElitistES(_population(4, seed=13), spec, torch.Generator())
    with pytest.raises(RuntimeError, match="before ask"):
        optimiser.tell(torch.zeros(4))
    optimiser.ask()
    with pytest.raises(ValueError, match=r"\[4\]"):
        optimiser.tell(torch.zeros(3))
    with pytest.raises(ValueError, match=r"\[4\]"):
        optimiser.tell(torch.zeros(4, 1))


def test_nonfinite_individuals_are_never_selected():
    spec = ESSpec(mu=2)
    population = _population(4, seed=12)
    population.params["t0"][3, 0] = float("nan")
    optimiser = ElitistES(population, spec, torch.Generator())
    optimiser.ask()
    assert optimiser.tell(np.full(4, 100.0)).tolist() == [100.0, 100.0, 100.0, -np.inf]
    assert optimiser.finite.tolist() == [True, True, True, False]
    population.params["t1"][:3, 0] = float("inf")
    with pytest.raises(records.TrainingDiverged, match="at generation 0"):
        ElitistES(population, spec, torch.Generator()).ask()


def test_batched_population_episodes_equal_one_by_one():
    # An episode's lattice and fire masks come from its env seed's stream: member k of a population
    # and the same NCA alone meet the same draws.
    ncas = [_random_nca(seed, TINY_NCA) for seed in (20, 21, 22)]
    population = stack_params([n.snapshot() for n in ncas])
    behaviours = set()
    for env_seed in (3, 4):
        batched = run_episodes(population, ncas[0], "CartPole-v1", np.full((1, 3), env_seed), 200)
        for k, nca in enumerate(ncas):
            alone = run_episodes(nca.stacked(), nca, "CartPole-v1", np.full((1, 1), env_seed), 200)
            assert alone.score[0, 0] == batched.score[0, k]
            assert alone.length[0, 0] == batched.length[0, k]
        behaviours.add(tuple(batched.score[0].tolist()))
    assert any(len(set(scores)) > 1 for scores in behaviours)  # the three NCAs do behave differently


def _tiny_run(generations: int, max_steps: int, **es) -> RunSpec:
    es_spec = ESSpec(**{"mu": 8, "generations": generations, "episodes": 2, **es})
    return RunSpec(control="es", nca=TINY_NCA, env=EnvSpec(max_steps=max_steps), es=es_spec)


def _fresh_state(seed: int) -> dict[str, torch.Tensor]:
    return NCA(TINY_NCA, 4, 2, torch.Generator().manual_seed(seed)).snapshot()


def test_train_es_is_deterministic_and_records_every_generation():
    spec = _tiny_run(generations=3, max_steps=60, sigma0=0.5, p0=0.5, tensor_fraction=0.5)
    logged = []
    first = train_es(spec, 1, _fresh_state(0), log=lambda step, values: logged.append((step, values)))
    second = train_es(spec, 1, _fresh_state(0))
    assert first.curve_steps == [0, 1, 2]
    assert first.curve_scores == second.curve_scores and first.evals == second.evals
    assert all(torch.equal(first.state[k], second.state[k]) for k in first.state)
    assert [step for step, _ in logged] == [0, 1, 2]
    keys = {records.ES_BEST, records.ES_MEAN, records.ES_SIGMA, records.ES_P, records.VALIDATION_SCORE}
    assert all(set(values) == keys for _, values in logged)
    assert [v[records.VALIDATION_SCORE] for _, v in logged] == first.curve_scores
    assert len(first.evals) == 3 * 2
    for generation, score in zip(first.curve_steps, first.curve_scores, strict=True):
        rows = [row for row in first.evals if row.step == generation]
        assert [row.episode for row in rows] == [0, 1]
        assert np.mean([row.score for row in rows]) == score  # the best individual's episodes
    assert first.best_state is first.state and first.state.keys() == _fresh_state(0).keys()


@pytest.mark.parametrize("seed", [0, 1])
def test_a_tiny_es_run_improves_cartpole_fitness(seed):
    # A fresh NCA has zero last layers: Q = 0, so it always pushes left and falls in ~10 steps.
    spec = _tiny_run(generations=6, max_steps=200, sigma0=0.5, p0=0.5, tensor_fraction=0.5)
    result = train_es(spec, seed, _fresh_state(seed))
    assert result.curve_scores[0] <= 12
    assert result.curve_scores[-1] > result.curve_scores[0] + 5
