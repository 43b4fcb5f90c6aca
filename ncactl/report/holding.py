"""Which runs hold the success score at the end of training (the LunarLander sections' lines).

The thesis counts a run as a success when one validation point passes the score (docs/method.md
section 7); a policy that passes 200 once and falls back has not learned to land. A run *holds*
the score when the mean of its last tenth of validation points (at least one point) is above it.
The mlp control, where an experiment has one, says whether the loop or the network is the limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pandas as pd

__all__ = ["HOLD_FRACTION", "final_scores", "holding_lines"]

HOLD_FRACTION = 0.1
"""The share of a run's last validation points whose mean decides whether it holds the score."""


def final_scores(points: pd.DataFrame) -> pd.DataFrame:
    """The mean of each run's last tenth of validation points.

    Args:
        points: one row per validation point (variant, seed, step, score), as
            ``figures.validation_points`` gives them.

    Returns:
        DataFrame (variant, seed, final_score), one row per run, sorted by variant and seed.
    """
    rows = []
    for (variant, seed), run in points.sort_values("step").groupby(["variant", "seed"], sort=True):
        last = max(1, math.ceil(HOLD_FRACTION * len(run)))
        rows.append({"variant": variant, "seed": seed, "final_score": float(run["score"].iloc[-last:].mean())})
    return pd.DataFrame(rows, columns=["variant", "seed", "final_score"])


def holding_lines(points: pd.DataFrame, variants: Sequence[str], success: float,
                  controls: Sequence[str] = ()) -> list[str]:
    """Markdown bullets: how many runs of each variant hold ``success``, and what limits the others.

    Args:
        points: validation points of one experiment's done runs (variant, seed, step, score).
        variants: the order to name them in; variants without points are left out.
        success: the environment's success score (LunarLander: 200).
        controls: the variants that are the loop's ceiling (the mlp rows), whose holding decides
            the second line.

    Returns:
        No lines when no variant has points; else the count, and where fewer than half of a
        network's runs hold, whether the control does (the loop is the limit) or not.
    """
    finals = final_scores(points)
    counts = {v: (int((g["final_score"] > success).sum()), len(g)) for v, g in finals.groupby("variant")}
    named = [v for v in variants if v in counts]
    if not named:
        return []
    lines = [f"- **holding {success:g} at the end** (the mean of a run's last tenth of validation points above "
             f"{success:g}; success % counts a single point): "
             + ", ".join(f"`{v}` {counts[v][0]} of {counts[v][1]}" for v in named) + "."]
    short = [v for v in named if v not in controls and 2 * counts[v][0] < counts[v][1]]
    ceiling = [v for v in named if v in controls]
    if short and ceiling:
        held = any(2 * counts[v][0] >= counts[v][1] for v in ceiling)
        names = ", ".join(f"`{v}`" for v in ceiling)
        lines.append(
            f"- Fewer than half the runs of {', '.join(f'`{v}`' for v in short)} hold {success:g}; "
            + (f"{names}, the same loop with an MLP, holds it in at least half: the network, not the loop, is "
               "the limit here." if held else
               f"so do those of {names}, the same loop with an MLP: at this budget the loop, not the network or its "
               "lattice, is the limit (docs/training-loop.md).")
        )
    return lines + [""]
