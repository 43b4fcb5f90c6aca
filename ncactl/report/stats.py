"""Aggregate statistics over runs (docs/method.md section 7): IQM, bootstrap intervals, percentages.

The interquartile mean follows rliable (Agarwal et al. 2021, "Deep RL at the edge of the
statistical precipice"): ``scipy.stats.trim_mean(x, 0.25)``. Intervals are percentile bootstraps
that resample whole runs (``scipy.stats.bootstrap``, or one vectorised resample for curves), every
one drawing from an explicit ``np.random.Generator``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import scipy.stats

__all__ = [
    "CI",
    "bootstrap_band",
    "bootstrap_ci",
    "difference_ci",
    "iqm",
    "percent",
]


class CI(NamedTuple):
    """A point estimate with its percentile bootstrap interval."""

    estimate: float
    low: float
    high: float


def iqm(x: np.ndarray | Sequence[float], axis: int | None = None) -> float | np.ndarray:
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)``, the mean of the middle 50%.

    Sort, drop ``int(0.25 * n)`` values from each end, average the rest (rliable's IQM); with
    fewer than 4 values nothing is dropped, so it equals the plain mean.

    Args:
        x: values, any shape.
        axis: axis to reduce; None flattens first (as rliable does).

    Returns:
        A float for ``axis=None``, else an array with ``axis`` removed. NaN for no values.
    """
    a = np.asarray(x, dtype=float)
    if a.size == 0 or (axis is not None and a.shape[axis] == 0):
        out = np.full(np.delete(a.shape, axis) if axis is not None else (), np.nan)
    else:
        out = scipy.stats.trim_mean(a, 0.25, axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def percent(flags: np.ndarray | Sequence[bool]) -> float:
    """Percentage of true values (propensity / success rate over runs); NaN for no runs.

    Args:
        flags: (runs,) booleans.
    """
    f = np.asarray(flags, dtype=bool).ravel()
    return float("nan") if f.size == 0 else 100.0 * float(f.mean())


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def bootstrap_ci(
    x: np.ndarray | Sequence[float],
    statistic: Callable[..., np.ndarray] = np.mean,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> CI:
    """Percentile bootstrap interval of ``statistic`` over one sample (runs resampled with replacement).

    ``scipy.stats.bootstrap(method="percentile")``: the ``n_boot`` resamples are the rows of
    ``rng.integers(0, n, (n_boot, n))``, the interval the linear-interpolated percentiles of their
    statistics.

    Args:
        x: (n,) one value per run; NaNs are dropped first.
        statistic: a reduction ``statistic(values, axis=-1)`` (np.mean, iqm, np.median, ...).
        n_boot: number of resamples.
        confidence: interval mass, e.g. 0.95 for the 2.5th-97.5th percentiles.
        seed: an int seeds a fresh ``np.random.default_rng``; a Generator is used as is.

    Returns:
        CI(estimate=statistic(x), low, high); all NaN for an empty sample. One value gives the
        degenerate interval [x, x].
    """
    a = np.asarray(x, dtype=float).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return CI(float("nan"), float("nan"), float("nan"))
    estimate = float(statistic(a, axis=-1))
    if a.size == 1:  # scipy wants two observations; every resample is the one value
        return CI(estimate, estimate, estimate)
    interval = scipy.stats.bootstrap((a,), statistic, n_resamples=n_boot, confidence_level=confidence,
                                     method="percentile", vectorized=True, rng=_rng(seed)).confidence_interval
    return CI(estimate, float(interval.low), float(interval.high))


def difference_ci(a: np.ndarray, b: np.ndarray, n_boot: int = 2000, seed: int | np.random.Generator = 0,
                  confidence: float = 0.95) -> tuple[float, float, float]:
    """mean(a) - mean(b) and its percentile bootstrap interval, each sample's runs resampled on their own.

    Args:
        a, b: (n_a,), (n_b,) one value per run, at least two each.
    Returns:
        (difference, low, high).
    """

    def difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean(x, axis=axis) - np.mean(y, axis=axis)

    interval = scipy.stats.bootstrap((a, b), difference, n_resamples=n_boot, confidence_level=confidence,
                                     method="percentile", vectorized=True, paired=False,
                                     rng=_rng(seed)).confidence_interval
    return float(difference(a, b)), float(interval.low), float(interval.high)


def bootstrap_band(
    curves: np.ndarray,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean curve over runs with a pointwise percentile bootstrap band (whole runs resampled).

    Args:
        curves: (runs, points) validation scores on a shared step grid; NaN where a run has no
            point (a shorter or failed run), ignored by the mean.
        n_boot, confidence, seed: as in ``bootstrap_ci``.

    Returns:
        (mean, low, high), each (points,).
    """
    c = np.asarray(curves, dtype=float)
    if c.ndim != 2 or c.shape[0] == 0:
        empty = np.full(c.shape[-1] if c.ndim == 2 else 0, np.nan)
        return empty, empty.copy(), empty.copy()
    with warnings.catch_warnings():
        # All-NaN columns (a step no resampled run covers) are expected: they stay NaN.
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(c, axis=0)
        idx = _rng(seed).integers(0, c.shape[0], size=(n_boot, c.shape[0]))
        boot = np.nanmean(c[idx], axis=1)  # (n_boot, points)
        tail = 100.0 * (1.0 - confidence) / 2.0
        low, high = np.nanpercentile(boot, [tail, 100.0 - tail], axis=0)
    return mean, low, high
