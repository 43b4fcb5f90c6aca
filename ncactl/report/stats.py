"""Aggregate statistics over runs (docs/method.md section 7): IQM, bootstrap intervals, percentages.

The interquartile mean and the stratified bootstrap follow rliable (Agarwal et al. 2021,
"Deep RL at the edge of the statistical precipice"). Everything is numpy only and every
resampling draws from an explicit ``np.random.Generator``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "CI",
    "bootstrap_band",
    "bootstrap_ci",
    "iqm",
    "percent",
    "stratified_bootstrap_ci",
]


class CI(NamedTuple):
    """A point estimate with its percentile bootstrap interval."""

    estimate: float
    low: float
    high: float


def iqm(x: np.ndarray | Sequence[float], axis: int | None = None) -> float | np.ndarray:
    """Interquartile mean: the mean of the middle 50% of the values.

    Same semantics as ``scipy.stats.trim_mean(x, 0.25)`` (rliable's IQM): sort, drop
    ``int(0.25 * n)`` values from each end, average the rest. With fewer than 4 values
    nothing is dropped, so it equals the plain mean.

    Args:
        x: values, any shape.
        axis: axis to reduce; None flattens first (as rliable does).

    Returns:
        A float for ``axis=None``, else an array with ``axis`` removed. NaN for no values.
    """
    a = np.asarray(x, dtype=float)
    if axis is None:
        a = a.ravel()
        axis = 0
    a = np.moveaxis(a, axis, -1)
    n = a.shape[-1]
    if n == 0:
        out = np.full(a.shape[:-1], np.nan)
        return float(out) if out.ndim == 0 else out
    cut = int(0.25 * n)
    middle = np.sort(a, axis=-1)[..., cut : n - cut]
    out = middle.mean(axis=-1)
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


def _interval(estimate: float, stats: np.ndarray, confidence: float) -> CI:
    tail = 100.0 * (1.0 - confidence) / 2.0
    stats = stats[np.isfinite(stats)]
    if stats.size == 0:
        return CI(float(estimate), float("nan"), float("nan"))
    low, high = np.percentile(stats, [tail, 100.0 - tail])
    return CI(float(estimate), float(low), float(high))


def bootstrap_ci(
    x: np.ndarray | Sequence[float],
    statistic: Callable[[np.ndarray], float] = np.mean,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> CI:
    """Percentile bootstrap interval of ``statistic`` over one sample (runs resampled with replacement).

    Args:
        x: (n,) one value per run; NaNs are dropped first.
        statistic: maps a (n,) array to a float (np.mean, iqm, np.median, ...).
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
    rng = _rng(seed)
    idx = rng.integers(0, a.size, size=(n_boot, a.size))
    stats = np.array([statistic(a[row]) for row in idx], dtype=float)
    return _interval(float(statistic(a)), stats, confidence)


def stratified_bootstrap_ci(
    samples: Mapping[str, np.ndarray | Sequence[float]] | Sequence[np.ndarray | Sequence[float]],
    statistic: Callable = np.mean,
    *,
    pooled: bool = True,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int | np.random.Generator = 0,
) -> CI:
    """Stratified percentile bootstrap: resample runs within each stratum (task), never across.

    Each resample draws ``len(stratum)`` values with replacement from every stratum separately,
    so every stratum keeps its size and only ever contributes its own values (rliable's
    ``StratifiedBootstrap`` over a runs x tasks score matrix, generalised to unequal sizes).

    Args:
        samples: strata as a dict name -> (n_k,) values (sorted by name) or a list of (n_k,).
        statistic: with ``pooled=True`` it receives the concatenation of the resampled strata,
            shape (sum n_k,); with ``pooled=False`` the list of resampled (n_k,) arrays.
        pooled: see ``statistic``.
        n_boot, confidence, seed: as in ``bootstrap_ci``.

    Returns:
        CI(estimate on the original strata, low, high); NaN if every stratum is empty.
    """
    if isinstance(samples, Mapping):
        strata = [np.asarray(samples[k], dtype=float).ravel() for k in sorted(samples)]
    else:
        strata = [np.asarray(s, dtype=float).ravel() for s in samples]
    strata = [s[np.isfinite(s)] for s in strata]
    strata = [s for s in strata if s.size]
    if not strata:
        return CI(float("nan"), float("nan"), float("nan"))

    def apply(parts: list[np.ndarray]) -> float:
        return float(statistic(np.concatenate(parts)) if pooled else statistic(parts))

    rng = _rng(seed)
    stats = np.empty(n_boot)
    for b in range(n_boot):
        stats[b] = apply([s[rng.integers(0, s.size, size=s.size)] for s in strata])
    return _interval(apply(strata), stats, confidence)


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
