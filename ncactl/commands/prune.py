"""``ncactl prune``: remove the stored runs that no table reads any more.

A run is stale when its experiment or variant is gone from experiments.yaml, or when its spec or
code version is not the current one (``ncactl.commands.report.staleness``, the rule by which the
report leaves it out). Two kinds of stale folder are kept: one whose manifest cannot be read (the
report lists it as unreadable; a person should look at it), and one that holds a training a current
job still needs and no current run holds (``ncactl train`` would copy it, or relabel it when only a
name or the seed count changed). Git history keeps every committed run readable; the MLflow mirror
is not touched (``ncactl sync`` into a fresh database rebuilds it from the store).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ncactl.commands.report import staleness
from ncactl.protocol import expand
from ncactl.specs import Experiments
from ncactl.store import Store, folder_parts, training_key


@dataclass(frozen=True)
class StaleRun:
    folder: Path
    why: str
    run_id: str = ""


@dataclass
class PruneList:
    """What ``prune`` would do with the stale folders of one scale."""

    remove: list[StaleRun]
    keep: list[StaleRun]  # why: the training a current job copies from it
    unreadable: list[Path]


def _needed(experiments: Experiments, scale: str) -> dict[str, str]:
    """Training key -> "experiment/variant seed N" of every current job at ``scale`` (none at a scale
    experiments.yaml no longer has)."""
    if scale not in experiments.scale_names:
        return {}
    jobs = expand(experiments, experiments.names, scale=scale)
    return {training_key(job.spec, job.seed): f"{job.spec.experiment}/{job.spec.variant} seed {job.seed}"
            for job in reversed(jobs)}


def stale_folders(store: Store, experiments: Experiments, names: list[str] | None = None) -> PruneList:
    """The stale run folders of ``store``'s scale, of the experiments ``names`` (None: all), sorted."""
    held: set[str] = set()  # trainings a current done run holds
    candidates, unreadable = [], []
    for folder in store.run_folders():
        experiment, variant, seed = folder_parts(folder)
        manifest = store.manifest(folder)
        if manifest is None or not manifest.get("run_id") or not seed.isdigit():
            if names is None or experiment in names:
                unreadable.append(folder)
            continue
        stale = staleness(experiment, variant, int(seed), manifest["run_id"], experiments, store.scale)
        if stale is None:
            if manifest.get("status") == "done":
                held.add(manifest.get("training_key", ""))
        elif names is None or experiment in names:
            candidates.append((StaleRun(folder, stale.why, manifest["run_id"]), manifest))
    needed = _needed(experiments, store.scale)
    listing = PruneList([], [], unreadable)
    for run, manifest in candidates:
        key = manifest.get("training_key", "")
        if manifest.get("status") == "done" and key in needed and key not in held:
            held.add(key)  # one folder per training is enough
            listing.keep.append(StaleRun(run.folder, f"holds the training of {needed[key]}, which `ncactl train` "
                                                     "copies from it", run.run_id))
        else:
            listing.remove.append(run)
    return listing


def remove(store: Store, stale: list[StaleRun]) -> dict[str, list[Path]]:
    """Remove the folders (each only if it still holds its stale run): outcome -> folders, the
    outcomes of :meth:`ncactl.store.Store.remove_run` (removed, busy, changed)."""
    outcomes: dict[str, list[Path]] = {"removed": [], "busy": [], "changed": []}
    for run in stale:
        outcomes[store.remove_run(run.folder, run.run_id)].append(run.folder)
    return outcomes
