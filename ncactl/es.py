"""Control training with the elitist (mu+lambda) evolution strategy (docs/method.md section 5).

The thesis's Appendices B-D. One generation, read top to bottom (:func:`train_es`, with the
optimiser :class:`ElitistES` asked for a population and told its fitness):

1. evaluate every individual: fitness = mean validation score over ``episodes`` episodes from
   fresh resets (the whole population in one batched rollout);
2. truncation selection keeps the best ``mu`` as parents (:func:`truncation_select`);
3. shuffle the parents; each consecutive pair makes two children by layer-wise crossover, every
   parameter tensor (with its strategy parameters) copied whole from one parent by a fair coin,
   the second child taking the complement (:func:`layerwise_crossover`);
4. mutate the children (:func:`mutate`); the next population is parents + children (lambda = mu,
   population 2 * mu). Parents survive unchanged and are re-evaluated next generation on new
   episode seeds: fitness is noisy, so an individual keeps its place only while it keeps scoring.

Every individual carries one mutation step size ``sigma_j`` and one mutation probability ``p_j``
per parameter tensor ``j``. Mutation picks ``round(tensor_fraction * n)`` tensors (at least one)
and, for each, updates its strategy parameters, then adds ``N(0, sigma_j)`` to the entries
where ``U < p_j``. Two update rules (``ESSpec.rule``):

- ``"lognormal"`` (default, docs/method.md): Schwefel's self-adaptation,
  ``sigma_j <- sigma_j * exp(tau' * N(0,1) + tau * N_j(0,1))`` with one shared draw per
  individual and one per tensor; ``p_j`` the same way (its own draws), clamped to [0, 1]. The
  learning rates are the standard values ``tau' = 1 / sqrt(2 n)``, ``tau = 1 / sqrt(2 sqrt(n))``
  with ``n`` the number of strategy parameters of each kind, i.e. the number of tensors. The new
  ``sigma_j`` and ``p_j`` are used for the mutation they come with.
- ``"literal"``: the thesis's Appendix B listing as written: the entry mask is drawn with the old
  ``p_j``; ``sigma_j <- sigma_j * exp(tau * N_j(0,1))`` (no shared draw); and
  ``p_j <- clamp(p_j + exp(tau * N_j(0,1)), 0, 1)``. The addition is the listing's slip (eq. 9
  multiplies): ``exp(.)`` is positive with median 1, so ``p_j`` never decreases, a single update
  of a tensor sets ``p_j = 1`` more often than not, and from then on that tensor has every entry
  mutated. Kept as an option so the paper's reading can be tried.

The ES core knows parameters and fitness only (evosax's ask/tell): :meth:`ElitistES.ask` gives the
population to evaluate, :meth:`ElitistES.tell` takes its fitness [P]. :func:`train_es` owns the
loop: ask, evaluate on the environment (:func:`ncactl.evaluate.run_episodes`), tell, record.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ncactl import records
from ncactl.evaluate import run_episodes
from ncactl.nca import Params, build_nca
from ncactl.records import EvalRow, TrainingResult
from ncactl.seeding import episode_seeds, numpy_rng, torch_generator
from ncactl.specs import ESSpec, RunSpec


@dataclass(frozen=True)
class Population:
    """P individuals: parameters and per-tensor strategy parameters.

    Attributes:
        params: tensors [P, ...]; column j of ``sigma`` / ``p`` belongs to ``list(params)[j]``.
        sigma: [P, n_tensors] mutation step sizes (> 0).
        p: [P, n_tensors] mutation probabilities in [0, 1].
    """

    params: Params
    sigma: Tensor
    p: Tensor

    def __post_init__(self) -> None:
        size, n = len(self), len(self.params)
        if self.sigma.shape != (size, n) or self.p.shape != (size, n):
            raise ValueError(f"sigma and p must be [{size}, {n}], got {tuple(self.sigma.shape)}, "
                             f"{tuple(self.p.shape)}")

    def __len__(self) -> int:
        return next(iter(self.params.values())).shape[0]

    def take(self, index: Tensor) -> Population:
        """The individuals at ``index`` (long [K]), in that order."""
        return Population({k: v[index] for k, v in self.params.items()}, self.sigma[index], self.p[index])

    def individual(self, i: int) -> dict[str, Tensor]:
        """Individual ``i``'s weights without the population dimension (cloned)."""
        return {k: v[i].clone() for k, v in self.params.items()}

    @staticmethod
    def concat(first: Population, second: Population) -> Population:
        return Population({k: torch.cat([v, second.params[k]]) for k, v in first.params.items()},
                          torch.cat([first.sigma, second.sigma]), torch.cat([first.p, second.p]))


def initial_population(state: dict[str, Tensor], size: int, spec: ESSpec) -> Population:
    """``size`` identical copies of one NCA's weights, sigma = sigma0 and p = p0 everywhere."""
    params = {k: v.detach().unsqueeze(0).repeat(size, *([1] * v.dim())) for k, v in state.items()}
    n = len(params)
    return Population(params, torch.full((size, n), spec.sigma0), torch.full((size, n), spec.p0))


# ----------------------------------------------------------------------------- operators

def truncation_select(fitness: Tensor | np.ndarray, mu: int) -> Tensor:
    """Indices of the ``mu`` fittest, best first; ties keep population order (stable sort).

    Args:
        fitness: [P]; NaN counts as -inf.
    Returns:
        long [mu].
    """
    fitness = torch.as_tensor(fitness, dtype=torch.float64).nan_to_num(nan=-math.inf)
    return torch.argsort(-fitness, stable=True)[:mu]


def layerwise_crossover(parent_a: Population, parent_b: Population,
                        generator: torch.Generator) -> tuple[Population, Population]:
    """Two children per parent pair: each tensor (and its sigma, p) whole from a or b.

    A fair coin per pair and tensor decides child 1's source; child 2 takes the other parent's
    tensor, so the pair of children holds every tensor of both parents exactly once.

    Args:
        parent_a, parent_b: K pairs (row k of each is pair k).
    Returns:
        (child_1, child_2), K individuals each.
    """
    coin = torch.rand(parent_a.sigma.shape, generator=generator) < 0.5  # [K, n]: True = from a

    def pick(a: Tensor, b: Tensor, from_a: Tensor) -> Tensor:
        return torch.where(from_a.view(-1, *([1] * (a.dim() - 1))), a, b)

    def child(from_a: Tensor) -> Population:
        params = {k: pick(v, parent_b.params[k], from_a[:, j]) for j, (k, v) in enumerate(parent_a.params.items())}
        return Population(params, torch.where(from_a, parent_a.sigma, parent_b.sigma),
                          torch.where(from_a, parent_a.p, parent_b.p))

    return child(coin), child(~coin)


def learning_rates(n_tensors: int) -> tuple[float, float]:
    """Schwefel's (tau', tau) = (1 / sqrt(2 n), 1 / sqrt(2 sqrt(n))) for n strategy parameters."""
    return 1.0 / math.sqrt(2.0 * n_tensors), 1.0 / math.sqrt(2.0 * math.sqrt(n_tensors))


def chosen_tensors(size: int, n_tensors: int, fraction: float, generator: torch.Generator) -> Tensor:
    """Which tensors each individual mutates: ``round(fraction * n)`` of them, at least one.

    Returns:
        bool [size, n_tensors], the same number of True per row, uniformly placed.
    """
    k = max(1, round(fraction * n_tensors))
    order = torch.rand(size, n_tensors, generator=generator).argsort(dim=1)
    return torch.zeros(size, n_tensors, dtype=torch.bool).scatter(1, order[:, :k], True)


def mutate(population: Population, spec: ESSpec, generator: torch.Generator) -> Population:
    """Self-adaptive per-tensor mutation of every individual (rule: ``spec.rule``, see module doc).

    Tensors not chosen keep their values, sigma and p bit for bit.

    Args:
        population: K individuals (tensors [K, ...], sigma / p [K, n]).
    Returns:
        the K mutated individuals.
    """
    size, n = population.sigma.shape
    chosen = chosen_tensors(size, n, spec.tensor_fraction, generator)
    tau_shared, tau = learning_rates(n)
    sigma, p = population.sigma, population.p
    if spec.rule == "lognormal":
        def lognormal(values: Tensor) -> Tensor:
            shared = torch.randn(size, 1, generator=generator)
            own = torch.randn(size, n, generator=generator)
            return values * torch.exp(tau_shared * shared + tau * own)

        new_sigma = lognormal(sigma)
        new_p = lognormal(p).clamp(0.0, 1.0)
        mask_p = new_p
    else:  # "literal": Appendix B as written
        new_sigma = sigma * torch.exp(tau * torch.randn(size, n, generator=generator))
        new_p = (p + torch.exp(tau * torch.randn(size, n, generator=generator))).clamp(0.0, 1.0)
        mask_p = p
    new_sigma = torch.where(chosen, new_sigma, sigma)
    new_p = torch.where(chosen, new_p, p)
    params = {}
    for j, (name, values) in enumerate(population.params.items()):
        shape = (-1, *([1] * (values.dim() - 1)))
        entries = torch.rand(values.shape, generator=generator) < mask_p[:, j].view(shape)
        noise = torch.randn(values.shape, generator=generator) * new_sigma[:, j].view(shape)
        params[name] = torch.where(entries & chosen[:, j].view(shape), values + noise, values)
    return Population(params, new_sigma, new_p)


def next_generation(population: Population, fitness: Tensor | np.ndarray, spec: ESSpec,
                    generator: torch.Generator) -> Population:
    """Select ``mu`` parents, shuffle, breed ``mu`` children; return parents + children.

    Args:
        population: P individuals; fitness: [P], higher is better.
    Returns:
        2 * mu individuals: the (shuffled) parents first, then the mutated children.
    """
    parents = population.take(truncation_select(fitness, spec.mu))
    parents = parents.take(torch.randperm(spec.mu, generator=generator))
    first, second = torch.arange(0, spec.mu, 2), torch.arange(1, spec.mu, 2)
    child_1, child_2 = layerwise_crossover(parents.take(first), parents.take(second), generator)
    children = mutate(Population.concat(child_1, child_2), spec, generator)
    return Population.concat(parents, children)


def finite_individuals(population: Population) -> Tensor:
    """bool [P]: the individuals whose every parameter is finite."""
    finite = torch.ones(len(population), dtype=torch.bool)
    for values in population.params.values():
        finite &= torch.isfinite(values).flatten(1).all(dim=1)
    return finite


class ElitistES:
    """The (mu+lambda)-ES as ask/tell: it sees parameters and fitness, nothing of environments.

    ``ask()`` returns the population to evaluate: the given one first, then, once its fitness was
    told, the next generation bred from it (:func:`next_generation`, draws from ``generator``).
    ``tell(fitness)`` takes that population's fitness [P]. An individual with non-finite
    parameters gets fitness -inf, so it is never selected.

    Args:
        population: the first generation (2 * mu individuals in a run).
        spec: ``mu``, the mutation and its rule.
        generator: the only source of randomness of the breeding.
    """

    def __init__(self, population: Population, spec: ESSpec, generator: torch.Generator) -> None:
        self.population, self.spec, self.generator = population, spec, generator
        self.generation = 0  # of ``population``: 0 = the given one
        self.finite: Tensor | None = None  # bool [P] of the asked population
        self.fitness: Tensor | None = None  # float64 [P] told for it

    def ask(self) -> Population:
        """The population to evaluate (asking again before a tell gives the same one).

        Raises:
            records.TrainingDiverged: every individual is non-finite.
        """
        if self.fitness is not None:
            self.population = next_generation(self.population, self.fitness, self.spec, self.generator)
            self.generation, self.fitness = self.generation + 1, None
        self.finite = finite_individuals(self.population)
        if not self.finite.any():
            raise records.TrainingDiverged(f"every ES individual is non-finite at generation {self.generation}")
        return self.population

    def tell(self, fitness: Tensor | np.ndarray) -> Tensor:
        """Take the asked population's fitness [P], higher is better.

        Returns:
            the fitness as selection sees it: float64 [P], -inf for non-finite individuals.
        """
        if self.finite is None:
            raise RuntimeError("tell() before ask(): there is no population to take fitness for")
        fitness = torch.as_tensor(fitness, dtype=torch.float64).clone()
        if fitness.shape != (len(self.population),):
            raise ValueError(f"fitness must be [{len(self.population)}], got {tuple(fitness.shape)}")
        fitness[~self.finite] = -math.inf
        self.fitness = fitness
        return fitness


# ----------------------------------------------------------------------------- control training

def train_es(spec: RunSpec, seed: int, initial_state: dict[str, Tensor],
             log: records.Log = records.no_log,
             progress: records.Progress = records.no_progress, device: str = "cpu") -> TrainingResult:
    """Evolve a population of copies of a pre-trained NCA; return the best individual.

    Fitness is the mean validation score over ``spec.es.episodes`` episodes from fresh resets
    and fresh lattices, up to ``spec.env.max_steps`` steps. Every individual of a generation
    sees the same episode seeds (drawn from the "eval" stream), and an episode's seed also seeds
    its fresh lattice and fire masks (``evaluate.run_episodes``, CODE_VERSION 0.3.0), so every
    individual meets the same start states and the same random draws: differences in fitness
    come from the weights alone (common random numbers), and an episode's draws do not depend on
    the population it is evaluated in. Each generation logs ES_BEST, ES_MEAN, ES_SIGMA, ES_P
    and VALIDATION_SCORE (= the best fitness) at step = generation index. The population (and
    every ES operator) stays on the CPU; its fitness episodes run on ``device``.

    Returns:
        ``state`` and ``best_state`` both the best individual of the last generation; the curve
        holds the best fitness of every generation (step = generation index, 0 = the initial
        population); ``evals`` the best individual's episodes of every generation;
        ``nonfinite_replaced`` counts individuals dropped for non-finite parameters.
    """
    es, started = spec.es, time.time()
    nca = build_nca(spec, seed, initial_state)
    optimiser = ElitistES(initial_population(nca.snapshot(), 2 * es.mu, es), es, torch_generator(seed, "mutation"))
    nca.to(device)
    eval_rng = numpy_rng(seed, "eval")
    result = TrainingResult(state={}, best_state={})
    for generation in range(es.generations):
        population = optimiser.ask()
        seeds = episode_seeds(eval_rng, es.episodes, evaluation=True)  # [E], shared by every individual
        episodes = run_episodes({k: v.to(device) for k, v in population.params.items()}, nca, spec.env.id,
                                np.repeat(seeds[:, None], len(population), axis=1), spec.env.max_steps,
                                overflow_ends=es.overflow_ends)
        fitness = optimiser.tell(episodes.score.mean(axis=0))  # [P]
        best = int(truncation_select(fitness, 1)[0])
        best_fitness = float(fitness[best])
        result.curve_steps.append(generation)
        result.curve_scores.append(best_fitness)
        result.evals.extend(EvalRow(generation, e, int(seeds[e]), float(episodes.score[e, best]),
                                    int(episodes.length[e, best])) for e in range(es.episodes))
        result.nonfinite_replaced += int((~optimiser.finite).sum())
        log(generation, {records.ES_BEST: best_fitness,
                         records.ES_MEAN: float(fitness[torch.isfinite(fitness)].mean()),
                         records.ES_SIGMA: float(population.sigma.mean()),
                         records.ES_P: float(population.p.mean()),
                         records.VALIDATION_SCORE: best_fitness})
        progress(generation + 1, es.generations)
    result.state = result.best_state = population.individual(best)
    result.wall_s = time.time() - started
    return result
