"""Metric names and the logging callback every training loop emits records through.

Training code never writes files: it calls ``log(step, {name: value})`` and returns its
result; the store decides where records go (docs/design.md, data flow). Names are ``stage/name``
strings defined once, here.
"""

from __future__ import annotations

from collections.abc import Callable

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
