"""The report's figures (docs/method.md section 7): validation curves, pre-training curves, lattices.

Each function takes DataFrames from the store, writes one PNG and returns its path, or returns
None (writing nothing) when it has no data. Figures are drawn on ``matplotlib.figure.Figure``
with the Agg canvas, never through pyplot, so no global backend or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ncactl.report.stats import bootstrap_band
from ncactl.report.written import wrote

__all__ = [
    "budget_fraction",
    "lattice_channels",
    "pretrain_curves",
    "validation_curves",
    "validation_points",
]

_DPI = 110
# No version string in the PNG, so the same inputs give the same bytes across matplotlib patches.
_PNG_METADATA = {"Software": None}
_LABEL_ORDER = {"bad": 0, "good": 1}


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI, metadata=_PNG_METADATA)
    return wrote(path)


def _runs(n: int) -> str:
    return f"{n} run" if n == 1 else f"{n} runs"


def _colour(i: int) -> str:
    return f"C{i % 10}"


def validation_points(
    evals: pd.DataFrame | None, experiment: str, *, stage: str | None = None
) -> pd.DataFrame:
    """Validation points: the mean score over a point's episodes, per run and step.

    Args:
        evals: one row per validation episode (experiment, variant, seed, stage, step, score).
        experiment: the experiment to select.
        stage: keep only this stage; None keeps every stage.

    Returns:
        DataFrame (variant, seed, step, score) sorted by variant, seed, step; empty if none.
    """
    cols = ["variant", "seed", "step", "score"]
    if evals is None or len(evals) == 0 or "experiment" not in evals:
        return pd.DataFrame(columns=cols)
    e = evals[evals["experiment"] == experiment]
    if stage is not None and "stage" in e:
        e = e[e["stage"] == stage]
    if len(e) == 0:
        return pd.DataFrame(columns=cols)
    points = e.groupby(["variant", "seed", "step"], sort=True)["score"].mean().reset_index()
    return points[cols]


def _grid(points: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, list]:
    """(steps,), (runs, steps) with NaN where a run has no point, and the run seeds."""
    wide = points.pivot_table(index="seed", columns="step", values="score", aggfunc="mean")
    wide = wide.sort_index().sort_index(axis=1)
    return wide.columns.to_numpy(dtype=float), wide.to_numpy(dtype=float), list(wide.index)


def budget_fraction(steps: np.ndarray, budgets_differ: bool) -> np.ndarray:
    """The mean panel's x for one variant: its steps, or step / last step when the variants' budgets differ.

    DDQN counts optimisation steps (10500) and the ES generations (150); on one shared step axis
    the ES curve would be squeezed against x = 0.

    Args:
        steps: (S,) this variant's validation steps, ascending; budgets_differ: the variants' last steps differ.
    """
    return steps / steps[-1] if budgets_differ else steps


PANELS_PER_ROW = 6
"""Per-variant panels of :func:`validation_curves` wrap into rows of this many (the sensitivity
experiment has some 40 variants: one row of them was 15400 pixels wide)."""


def validation_curves(
    evals: pd.DataFrame | None,
    experiment: str,
    variants: Sequence[str] | None,
    path: str | Path,
    *,
    title: str | None = None,
    stage: str | None = None,
    xlabel: str = "training step",
    ylabel: str = "validation score",
    thresholds: tuple[float, float] | None = None,
    n_boot: int = 2000,
    seed: int = 0,
) -> Path | None:
    """Per-run curves (one panel per variant) above the mean curves with 95% bootstrap bands.

    Args:
        evals: validation episodes (see ``validation_points``).
        experiment: the experiment to plot.
        variants: panel / colour order; None takes the stored variants in sorted order.
        path: the PNG to write.
        title, xlabel, ylabel: figure text.
        stage: the evals stage holding the validation points (None: all rows).
        thresholds: (propensity, success) score lines to draw, e.g. (150, 500).
        n_boot, seed: the pointwise band resamples whole runs (``stats.bootstrap_band``).

    Returns:
        The written path, or None when the experiment has no validation points.
    """
    points = validation_points(evals, experiment, stage=stage)
    present = sorted(points["variant"].unique())
    variants = [v for v in (variants or present) if v in present]
    if not variants:
        return None
    n = len(variants)
    cols = min(n, PANELS_PER_ROW)
    rows = -(-n // cols)
    fig = Figure(figsize=(max(4.0 * cols, 8.0), 3.75 * rows + 3.75 + 0.15 * max(0, n - 8)), layout="constrained")
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[1.0] * rows + [1.0 + 0.04 * max(0, n - 8)])
    top = [fig.add_subplot(grid[i // cols, i % cols]) for i in range(n)]
    for ax in top[1:]:
        ax.sharey(top[0])
    bottom = fig.add_subplot(grid[rows, :])
    grids = [_grid(points[points["variant"] == variant]) for variant in variants]
    budgets_differ = len({steps[-1] for steps, _, _ in grids}) > 1
    for i, (variant, (steps, curves, seeds)) in enumerate(zip(variants, grids, strict=True)):
        ax = top[i]
        for j, (run_seed, curve) in enumerate(zip(seeds, curves, strict=True)):
            ok = np.isfinite(curve)
            ax.plot(steps[ok], curve[ok], color=_colour(j), lw=1.0, alpha=0.85, label=f"seed {run_seed}")
        ax.set_title(f"{variant}: {_runs(len(seeds))}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if len(seeds) <= 10:
            ax.legend(fontsize="x-small", ncol=2, loc="upper left")
        mean, low, high = bootstrap_band(curves, n_boot=n_boot, seed=seed)
        x = budget_fraction(steps, budgets_differ)
        bottom.plot(x, mean, color=_colour(i), lw=2.0, label=f"{variant} (mean of {_runs(len(seeds))})")
        if n <= 8:  # forty overlapping bands hide every line
            bottom.fill_between(x, low, high, color=_colour(i), alpha=0.2, lw=0)
    _threshold_lines([*top, bottom], thresholds)
    bottom.set_title("mean over runs" + (", shaded: 95% bootstrap interval over runs" if n <= 8 else
                                         " (intervals: the experiment's table)"))
    bottom.set_xlabel("fraction of the training budget" if budgets_differ else xlabel)
    bottom.set_ylabel(ylabel)
    bottom.legend(fontsize="small" if n <= 8 else "x-small", loc="upper left", ncol=1 if n <= 8 else 3)
    fig.suptitle(title or f"{experiment}: validation score during training")
    return _save(fig, path)


def _threshold_lines(axes, thresholds: tuple[float, float] | None) -> None:
    if thresholds is None:
        return
    for ax in axes:
        for value, style, name in zip(thresholds, (":", "--"), ("propensity", "success"), strict=True):
            ax.axhline(
                value,
                color="grey",
                ls=style,
                lw=0.8,
                label=f"{name} threshold ({value:g})" if ax is axes[-1] else None,
            )


def pretrain_curves(
    metrics: pd.DataFrame | None,
    summaries: pd.DataFrame | None,
    key: str,
    path: str | Path,
    *,
    title: str,
    ylabel: str,
    logy: bool | None = None,
) -> Path | None:
    """One metric over pre-training steps, per run (thin) and per group mean (thick).

    Runs are grouped by (arch, pretrain) from ``summaries``; a pre-training shared by several
    experiments (same arch, method and seed: one cached computation) is drawn once.

    Args:
        metrics: long format (experiment, variant, seed, stage, step, key, value).
        summaries: one row per run, for the arch and pretrain columns (may be None: runs are
            then labelled experiment/variant).
        key: the metric, e.g. "pretrain/loss" or "pretrain/xi".
        path: the PNG to write.
        title, ylabel: figure text.
        logy: log y axis; None chooses it when all values are positive and span > 2 decades.

    Returns:
        The written path, or None when no run logged ``key``.
    """
    if metrics is None or len(metrics) == 0 or "key" not in metrics:
        return None
    m = metrics[metrics["key"] == key]
    m = m[np.isfinite(m["value"].to_numpy(dtype=float))]
    if len(m) == 0:
        return None
    runs = m[["experiment", "variant", "seed"]].drop_duplicates()
    runs = _label_runs(runs, summaries).sort_values(["group", "experiment", "variant", "seed"])
    runs = runs.drop_duplicates(["group", "seed"], keep="first")
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    ax = fig.add_subplot()
    for i, (group, members) in enumerate(runs.groupby("group", sort=True)):
        picked = m.merge(members[["experiment", "variant", "seed"]], on=["experiment", "variant", "seed"])
        wide = picked.pivot_table(
            index=["experiment", "variant", "seed"], columns="step", values="value", aggfunc="mean"
        ).sort_index(axis=1)
        steps = wide.columns.to_numpy(dtype=float)
        values = wide.to_numpy(dtype=float)
        for curve in values:
            ok = np.isfinite(curve)
            ax.plot(steps[ok], curve[ok], color=_colour(i), lw=0.7, alpha=0.35)
        with np.errstate(invalid="ignore"):
            mean = np.nanmean(values, axis=0)
        ax.plot(steps, mean, color=_colour(i), lw=2.0, label=f"{group} (mean of {_runs(len(values))})")
    values = m["value"].to_numpy(dtype=float)
    if logy is None:
        logy = bool(values.max() > 100 * max(np.abs(values[values != 0]).min(initial=np.inf), 1e-12))
    if logy:
        # symlog: xi is 0 where no fit point exists and 1000 at the fit's cap (a flat C(r))
        ax.set_yscale("symlog", linthresh=float(max(np.abs(values[values != 0]).min(initial=1.0), 1e-3)))
    ax.set_xlabel("pre-training step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize="small")
    return _save(fig, path)


def _label_runs(runs: pd.DataFrame, summaries: pd.DataFrame | None) -> pd.DataFrame:
    keys = ["experiment", "variant", "seed"]
    have = summaries is not None and all(c in summaries for c in [*keys, "arch", "pretrain"])
    if have:
        runs = runs.merge(summaries[[*keys, "arch", "pretrain"]].drop_duplicates(keys), on=keys, how="left")
    else:
        runs = runs.assign(arch=np.nan, pretrain=np.nan)
    known = runs["arch"].notna() & runs["pretrain"].notna()
    by_run = runs["experiment"].astype(str) + "/" + runs["variant"].astype(str)
    by_spec = runs["arch"].astype(str) + ", " + runs["pretrain"].astype(str) + " pre-training"
    runs["group"] = np.where(known, by_spec, by_run)
    return runs


def lattice_channels(
    lattices: pd.DataFrame | None,
    path: str | Path,
    *,
    experiment: str | None = None,
    n_channels: int = 2,
    title: str | None = None,
) -> Path | None:
    """The top information channels of final lattices, one row per (label, variant, seed).

    "Top" channels are the ``n_channels`` with the largest spatial variance among the
    information channels (all but the last, readout channel, when there are more than
    ``n_channels``). Grey scale as in the thesis: white positive, black negative, grey zero.

    Args:
        lattices: (experiment, variant, seed, label, channel, row, col, value); label is "good"
            or "bad".
        path: the PNG to write.
        experiment: keep one experiment; None keeps all.
        n_channels: channels shown per lattice.
        title: figure title.

    Returns:
        The written path, or None when there is no lattice.
    """
    if lattices is None or len(lattices) == 0:
        return None
    lat = lattices if experiment is None else lattices[lattices["experiment"] == experiment]
    if len(lat) == 0:
        return None
    keys = ["experiment", "variant", "seed", "label"]
    groups = sorted(
        lat.groupby(keys, sort=False).groups,
        key=lambda k: (_LABEL_ORDER.get(k[3], 2), str(k[3]), str(k[0]), str(k[1]), k[2]),
    )
    fig = Figure(figsize=(3.4 * n_channels + 1.0, 3.0 * len(groups)), layout="constrained")
    axes = fig.subplots(len(groups), n_channels, squeeze=False)
    for r, group in enumerate(groups):
        cube, ids = _cube(lat[(lat[keys] == pd.Series(group, index=keys)).all(axis=1)])
        chosen = _top_channels(cube, ids, n_channels)
        vmax = max(float(np.abs(cube[[i for _, i in chosen]]).max()), 1e-12)
        name = f"{group[3]}: {group[1]} seed {group[2]}"
        image = None
        for c, ax in enumerate(axes[r]):
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(chosen):
                ax.set_visible(False)
                continue
            channel, index = chosen[c]
            image = ax.imshow(cube[index], cmap="gray", vmin=-vmax, vmax=vmax, interpolation="nearest")
            ax.set_title(f"{name}\nchannel {channel}", fontsize="small")
        if image is not None:
            fig.colorbar(image, ax=list(axes[r]), shrink=0.8, label="cell value")
    fig.suptitle(title or "Top information channels of final lattices")
    return _save(fig, path)


def _cube(rows: pd.DataFrame) -> tuple[np.ndarray, list]:
    """(channels, H, W) values from long rows, and the channel ids in that axis's order."""
    ids = sorted(rows["channel"].unique())
    h, w = int(rows["row"].max()) + 1, int(rows["col"].max()) + 1
    cube = np.zeros((len(ids), h, w))
    ci = rows["channel"].map({ch: i for i, ch in enumerate(ids)}).to_numpy()
    cube[ci, rows["row"].to_numpy(int), rows["col"].to_numpy(int)] = rows["value"].to_numpy(float)
    return cube, ids


def _top_channels(cube: np.ndarray, ids: list, n: int) -> list[tuple]:
    """[(channel id, index into cube)] of the ``n`` highest-variance information channels."""
    candidates = list(range(len(ids)))
    if len(ids) > n:
        candidates = candidates[:-1]  # the last channel is the readout, not information
    variance = {i: float(cube[i].var()) for i in candidates}
    picked = sorted(sorted(candidates, key=lambda i: (-variance[i], i))[:n])
    return [(ids[i], i) for i in picked]
