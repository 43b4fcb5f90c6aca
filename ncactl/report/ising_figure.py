"""Ising validation figures (the thesis's Figs. 1-2; docs/method.md sections 6-7).

Reads the scan and profile rows of ``ncactl.criticality.ising_study`` as DataFrames; never
imports torch.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

ISING_TC = 2.0 / np.log(1.0 + np.sqrt(2.0))  # Onsager; kept here so the report needs no torch
THESIS_TC = 2.18  # the thesis's reading of its own Fig. 1, shown for comparison only

XI_FIGURE = "ising_xi_vs_temperature.png"
PROFILE_FIGURE = "ising_correlation_profiles.png"

_SCAN_COLUMNS = {"L", "temperature", "replica", "xi"}
_PROFILE_COLUMNS = {"L", "temperature", "r", "c"}


def _require(frame: pd.DataFrame, columns: set[str], name: str) -> None:
    missing = columns - set(frame.columns)
    if missing:
        raise ValueError(f"{name} lacks columns {sorted(missing)}")
    if frame.empty:
        raise ValueError(f"{name} is empty")


def _mark_critical_temperatures(ax: plt.Axes) -> None:
    ax.axvline(ISING_TC, color="black", linewidth=1.0, label=f"exact $T_c$ = {ISING_TC:.3f}")
    ax.axvline(THESIS_TC, color="grey", linewidth=1.0, linestyle="--",
               label=f"thesis ({THESIS_TC})")


def _plot_xi_vs_temperature(scan: pd.DataFrame, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for size, group in sorted(scan.groupby("L"), key=lambda item: item[0]):
        stats = group.groupby("temperature")["xi"].quantile([0.25, 0.5, 0.75]).unstack()
        temps = stats.index.to_numpy(dtype=float)
        n_rep = group.groupby("temperature")["xi"].size().max()
        line, = ax.plot(temps, stats[0.5], marker="o", label=f"L = {size} (median of {n_rep})")
        ax.fill_between(temps, stats[0.25], stats[0.75], color=line.get_color(), alpha=0.25,
                        linewidth=0)
    _mark_critical_temperatures(ax)
    ax.set_xlabel("temperature T")
    ax.set_ylabel(r"fitted correlation length $\xi$")
    ax.set_title(r"2D Ising: $\xi$ from the exponential fit of C(r) (band: IQR)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _three_temperatures(available: np.ndarray) -> list[float]:
    """The temperatures nearest to 2.0, T_c and 3.0 (the thesis plots 2, 2.18, 3), distinct."""
    chosen: list[float] = []
    for target in (2.0, ISING_TC, 3.0):
        remaining = [t for t in available if t not in chosen]
        if remaining:
            chosen.append(min(remaining, key=lambda t: abs(t - target)))
    return sorted(chosen)


def _plot_profiles(profiles: pd.DataFrame, path: Path) -> Path:
    size = profiles["L"].max()
    frame = profiles[profiles["L"] == size]
    temps = _three_temperatures(np.sort(frame["temperature"].unique()))
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for temperature in temps:
        curve = frame[frame["temperature"] == temperature].sort_values("r")
        positive = curve[curve["c"] > 0]  # log axis: C(r) <= 0 (noise) is left out
        ax.plot(positive["r"], positive["c"], marker="o", label=f"T = {temperature:g}")
    ax.axvline(size / 4, color="grey", linewidth=0.8, linestyle=":", label="fit range ends (L/4)")
    ax.set_yscale("log")
    ax.set_xlabel("distance r (sites)")
    ax.set_ylabel("dynamic correlation C(r)")
    ax.set_title(f"2D Ising, L = {size}: C(r) (exact $T_c$ = {ISING_TC:.3f})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def render_ising_figures(scan: pd.DataFrame, profiles: pd.DataFrame, out_dir: Path) -> list[Path]:
    """Write the xi(T) and C(r) figures of the Ising validation.

    Args:
        scan: scan rows of ``ising_study`` (columns L, temperature, replica, xi), one or more L.
        profiles: profile rows of ``ising_study`` (columns L, temperature, r, c); the figure shows
            the largest L at the temperatures nearest 2.0, T_c and 3.0.
        out_dir: created if missing.

    Returns:
        Paths of ``ising_xi_vs_temperature.png`` and ``ising_correlation_profiles.png``.
    """
    _require(scan, _SCAN_COLUMNS, "scan")
    _require(profiles, _PROFILE_COLUMNS, "profiles")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        _plot_xi_vs_temperature(scan, out_dir / XI_FIGURE),
        _plot_profiles(profiles, out_dir / PROFILE_FIGURE),
    ]
