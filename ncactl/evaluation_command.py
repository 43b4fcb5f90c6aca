"""Commands on one stored controller: ``ncactl evaluate`` (episodes under a robustness condition)
and ``ncactl criticality reach`` (what of the observation reaches the output cells); both store
their rows as Parquet in the run folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ncactl.envs import env_info
from ncactl.evaluate import Condition, run_episodes
from ncactl.nca import NCA
from ncactl.seeding import episode_seeds, numpy_rng, torch_generator
from ncactl.specs import RunSpec
from ncactl.store import Store, StoreError, load_model_bytes, read_run, write_parquet


def find_run(store: Store, run: str) -> Path:
    """A run folder from a path or a run id."""
    folder = Path(run)
    if folder.is_dir():
        return folder
    for scaled in store.scales():
        for candidate in scaled.run_folders():
            manifest = scaled.manifest(candidate)
            if manifest and manifest.get("run_id") == run:
                return candidate
    raise StoreError(f"no run folder or run id {run!r} (looked in every scale under {store.root})")


def load_controller(folder: Path, weights: str = "final") -> tuple[RunSpec, NCA]:
    data = read_run(folder)
    if data["manifest"].get("status") != "done":
        raise StoreError(f"{folder} is a failed run: {data['manifest'].get('reason', '')}")
    try:
        payload = torch.load(load_model_bytes(folder), weights_only=True)
        spec = RunSpec.model_validate(payload["spec"])
        state = payload["best_state" if weights == "best" and "best_state" in payload else "state"]
    except Exception as error:  # torch.load raises many kinds (UnpicklingError, EOFError, ...)
        raise StoreError(f"{folder / 'model.pt'} is corrupt: {type(error).__name__}: {str(error)[:200]}") from None
    info = env_info(spec.env.id)
    nca = NCA(spec.nca, info.obs_dim, info.n_actions, torch.Generator().manual_seed(0))
    nca.params.load_state_dict(state)
    return spec, nca


def replace_rows(path: Path, rows: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """Write ``rows`` into the Parquet file at ``path``, replacing stored rows with the same values
    in ``keys`` (``rows`` must hold one combination of them); return the file's rows."""
    if path.is_file():
        old = pd.read_parquet(path)
        same = (old[keys] == rows[keys].iloc[0]).all(axis=1)
        rows = pd.concat([old[~same], rows], ignore_index=True)
    write_parquet(rows, path)
    return rows


def evaluate_run(run: str, store: Store, *, episodes: int, max_steps: int, condition: str, weights: str,
                 gif: Path | None, seed: int) -> pd.DataFrame:
    """Evaluate; append rows to ``robustness.parquet`` in the run folder; return a summary table."""
    folder = find_run(store, run)
    spec, nca = load_controller(folder, weights)
    parsed = Condition.parse(condition, nca.n_obs)
    seeds = episode_seeds(numpy_rng(seed, "eval"), episodes, evaluation=True)
    with torch.no_grad():
        result = run_episodes(nca.stacked(), nca, spec.env.id, seeds.reshape(-1, 1), max_steps,
                              torch_generator(seed, "eval"), parsed)
    rows = pd.DataFrame({"condition": condition, "weights": weights, "episode": np.arange(episodes),
                         "env_seed": seeds, "score": result.score[:, 0].astype(float),
                         "length": result.length[:, 0].astype(np.int64), "max_steps": max_steps})
    rows = replace_rows(folder / "robustness.parquet", rows, ["condition", "weights"])
    if gif is not None:
        from ncactl.animation import write_gif

        write_gif(spec, nca, gif, int(seeds[0]), max_steps, torch_generator(seed, "eval"), parsed)
    mine = rows[(rows["condition"] == condition) & (rows["weights"] == weights)]
    high = env_info(spec.env.id).success_high
    return pd.DataFrame([{"episodes": len(mine), "mean": mine["score"].mean(), "std": mine["score"].std(ddof=0),
                          "min": mine["score"].min(), "max": mine["score"].max(),
                          f"> {high:g}": int((mine["score"] > high).sum())}])


def reach_of_run(run: str, store: Store, *, samples: int, weights: str, seed: int) -> pd.DataFrame:
    """Input reach (:func:`ncactl.reach.input_reach`) of a stored run; kept in ``reach.parquet``.

    Returns:
        one row: weights, samples, seed and the reach measures.
    """
    from ncactl.reach import input_reach

    folder = find_run(store, run)
    _, nca = load_controller(folder, weights)
    measures = input_reach(nca.stacked(), nca, torch_generator(seed, "reach"), samples=samples)
    row = pd.DataFrame([{"weights": weights, "samples": samples, "seed": seed, **measures}])
    return replace_rows(folder / "reach.parquet", row, ["weights", "samples", "seed"]).tail(1)
