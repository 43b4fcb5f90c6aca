"""Metric names, the logging callback every training loop emits records through, and the result
a control training returns.

Training code never writes files: it calls ``log(step, {name: value})`` and returns its
result; the store decides where records go (docs/design.md, data flow). Names are ``stage/name``
strings defined once, here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:  # records stays a leaf without torch; the weights are torch tensors
    from torch import Tensor

Log = Callable[[int, dict[str, float]], None]
Progress = Callable[[int, int], None]

PRETRAIN_LOSS = "pretrain/loss"
PRETRAIN_TASK_LOSS = "pretrain/task_loss"
PRETRAIN_BOUND = "pretrain/bound_penalty"
PRETRAIN_XI = "pretrain/xi"
TRAIN_TD_LOSS = "train/td_loss"
TRAIN_EPSILON = "train/epsilon"
TRAIN_Q_MEAN = "train/q_mean"
TRAIN_NONFINITE = "train/nonfinite_lattices"
TRAIN_ACTING_ABSMAX = "train/acting_lattice_absmax"
VALIDATION_SCORE = "validation/score"
ES_BEST = "es/best_fitness"
ES_MEAN = "es/mean_fitness"
ES_SIGMA = "es/mean_sigma"
ES_P = "es/mean_p"


class TrainingDiverged(RuntimeError):
    """A loss or the model became non-finite; the run ends as failed with this reason."""


def no_log(step: int, values: dict[str, float]) -> None:
    """A sink that drops every record."""


def no_progress(done: int, total: int) -> None:
    """A progress callback that shows nothing."""


class EvalRow(NamedTuple):
    """One validation episode of a control training.

    ``step`` is the DDQN optimisation step or the ES generation of the validation point;
    ``episode`` its index there; ``env_seed`` the reset seed (which also seeds the episode's
    lattice and fire masks); ``score`` steps survived or return; ``length`` steps taken.
    """

    step: int
    episode: int
    env_seed: int
    score: float
    length: int


@dataclass
class TrainingResult:
    """What a control training (DDQN or ES) returns.

    Attributes:
        state: the final weights (ES: the best individual of the last generation), CPU tensors
            without a population dimension.
        best_state: the weights of the best validation point (ES: the same as ``state``).
        curve_steps, curve_scores: the validation curve [V]: step (optimisation step or
            generation) and mean score (ES: the best fitness) of every validation point.
        evals: every validation episode behind the curve (ES: the best individual's).
        nonfinite_replaced: lattices (DDQN) or individuals (ES) replaced for non-finite values.
        wall_s: seconds the training took (over every session of a resumed run).
        resumed_from: where a resumed run went on from, oldest first: ``{"step": the checkpoint's
            step, "cpu": the CPU model that ran up to it, "wall_s": training seconds up to it}`` and the
            checkpoint's facts (the protocol's ``"commit"``); empty: never interrupted.
    """

    state: dict[str, Tensor]
    best_state: dict[str, Tensor]
    curve_steps: list[int] = field(default_factory=list)
    curve_scores: list[float] = field(default_factory=list)
    evals: list[EvalRow] = field(default_factory=list)
    nonfinite_replaced: int = 0
    wall_s: float = 0.0
    resumed_from: list[dict] = field(default_factory=list)
