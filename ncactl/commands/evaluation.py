"""Commands on one stored controller: ``ncactl evaluate`` (episodes under a robustness condition)
and ``ncactl criticality reach`` (what of the observation reaches the output cells); both store
their rows as Parquet in the run folder.

Stored rows are never replaced: each evaluation is keyed by everything that defines its numbers
(:data:`EVALUATION_KEYS`, :data:`REACH_KEYS`, the code version included) and appended beside the
earlier ones; asking again for an evaluation that is stored returns the stored rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ncactl.animation import write_gif
from ncactl.env_facts import END_CAUSES, env_info
from ncactl.evaluate import Condition, run_episodes
from ncactl.nca import NCA, build_nca
from ncactl.options import Weights
from ncactl.reach import input_reach
from ncactl.seeding import episode_seeds, numpy_rng, torch_generator
from ncactl.specs import RunSpec
from ncactl.store import CODE_VERSION, Store, StoreError, ensure_writable_file, load_model_bytes, read_run

EVALUATION_KEYS = ["condition", "weights", "eval_seed", "episodes", "max_steps", "code_version"]
"""What defines an evaluation in ``robustness.parquet`` (the episode seeds follow from seed and count)."""
REACH_KEYS = ["weights", "samples", "eval_seed", "code_version"]
"""What defines a row of ``reach.parquet``."""
WEIGHTS = tuple(w.value for w in Weights)


def load_controller(folder: Path, weights: str = "final") -> tuple[RunSpec, NCA]:
    if weights not in WEIGHTS:
        raise ValueError(f"unknown weights {weights!r}; use {' or '.join(WEIGHTS)}")
    data = read_run(folder)
    if data["manifest"].get("status") != "done":
        raise StoreError(f"{folder} is a failed run: {data['manifest'].get('reason', '')}")
    try:
        payload = torch.load(load_model_bytes(folder), weights_only=True)
        spec = RunSpec.model_validate(payload["spec"])
        state = payload["best_state" if weights == "best" and "best_state" in payload else "state"]
    except Exception as error:  # torch.load raises many kinds (UnpicklingError, EOFError, ...)
        raise StoreError(f"{folder / 'model.pt'} is corrupt: {type(error).__name__}: {str(error)[:200]}") from None
    return spec, build_nca(spec, int(data["manifest"]["seed"]), state)  # the run's init stream, then its weights


def evaluate_run(run: str, store: Store, *, episodes: int, max_steps: int, condition: str, weights: str,
                 gif: Path | None, seed: int) -> tuple[pd.DataFrame, bool]:
    """Evaluate; append the episodes to ``robustness.parquet`` in the run folder.

    Every argument is checked (and the GIF's folder probed) before any episode runs.

    Returns:
        (a one-row summary of this evaluation's episodes, True when they were run and added now;
        False: the same evaluation was stored already and its stored rows are summarised).
    """
    if gif is not None:
        ensure_writable_file(gif)
    folder = store.find_run(run)
    spec, nca = load_controller(folder, weights)
    parsed = Condition.parse(condition, nca.n_obs)
    seeds = episode_seeds(numpy_rng(seed, "eval"), episodes, evaluation=True)
    key = dict(zip(EVALUATION_KEYS, (condition, weights, seed, episodes, max_steps, CODE_VERSION), strict=True))
    mine, added = store.run_rows(folder, "robustness", key), False
    if mine is None:
        with torch.no_grad():
            result = run_episodes(nca.stacked(), nca, spec.env.id, seeds.reshape(-1, 1), max_steps, parsed)
        rows = pd.DataFrame({"condition": condition, "weights": weights, "episode": np.arange(episodes),
                             "env_seed": seeds, "score": result.score[:, 0].astype(float),
                             "length": result.length[:, 0].astype(np.int64), "end": result.end[:, 0],
                             "max_steps": max_steps,
                             "eval_seed": seed, "episodes": episodes, "code_version": CODE_VERSION})
        mine, added = store.add_run_rows(folder, "robustness", rows, EVALUATION_KEYS)
    if gif is not None:
        manifest = store.manifest(folder) or {}
        label = f"{manifest.get('experiment', '?')} / {manifest.get('variant', '?')} / seed {manifest.get('seed', '?')}"
        write_gif(spec, nca, gif, int(seeds[0]), max_steps, parsed,
                  title=f"{label}, {weights} weights, {condition}, env seed {int(seeds[0])}")
    high = env_info(spec.env.id).success_high
    summary = pd.DataFrame([{"episodes": len(mine), "mean": mine["score"].mean(), "std": mine["score"].std(ddof=0),
                             "min": mine["score"].min(), "max": mine["score"].max(),
                             f"> {high:g}": int((mine["score"] > high).sum()), "ends": ends_text(mine)}])
    return summary, added


def ends_text(rows: pd.DataFrame) -> str:
    """How the episodes of ``rows`` ended, counted: for example ``"cap 2, cart 6"`` (``env_facts.END_CAUSES``
    order; rows stored before the end was recorded count as ``unknown``)."""
    ends = rows["end"].fillna("unknown") if "end" in rows else pd.Series("unknown", index=rows.index)
    counts = ends.value_counts()
    order = [cause for cause in (*END_CAUSES, "unknown") if cause in counts]
    return ", ".join(f"{cause} {int(counts[cause])}" for cause in order)


def reach_of_run(run: str, store: Store, *, samples: int, weights: str, seed: int) -> tuple[pd.DataFrame, bool]:
    """Input reach (:func:`ncactl.reach.input_reach`) of a stored run; appended to ``reach.parquet``.

    Returns:
        (one row: weights, samples, eval_seed, code_version and the reach measures; True when it was
        computed and added now, False when the same row was stored already).
    """
    folder = store.find_run(run)
    _, nca = load_controller(folder, weights)
    stored = store.run_rows(folder, "reach", dict(zip(REACH_KEYS, (weights, samples, seed, CODE_VERSION), strict=True)))
    if stored is not None:
        return stored.tail(1), False
    measures = input_reach(nca.stacked(), nca, torch_generator(seed, "reach"), samples=samples)
    row = pd.DataFrame([{"weights": weights, "samples": samples, "eval_seed": seed, "code_version": CODE_VERSION, **measures}])
    stored, added = store.add_run_rows(folder, "reach", row, REACH_KEYS)
    return stored.tail(1), added
