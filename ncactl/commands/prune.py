"""``ncactl prune``: remove the stored runs that no table reads any more.

A run is stale when its experiment or variant is gone from experiments.yaml, or when its spec or
code version is not the current one (``ncactl.commands.report.staleness``, the rule by which the
report leaves it out). Git history keeps every committed run readable; the MLflow mirror is not
touched (it is rebuilt from the store by ``ncactl sync`` into a fresh database).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ncactl.commands.report import staleness
from ncactl.specs import Experiments
from ncactl.store import Store


@dataclass(frozen=True)
class StaleRun:
    folder: Path
    why: str


def stale_folders(store: Store, experiments: Experiments, names: list[str] | None = None) -> list[StaleRun]:
    """The stale run folders of ``store``'s scale, of the experiments ``names`` (None: all), sorted."""
    stale = []
    for folder in store.run_folders():
        manifest = store.manifest(folder) or {}
        experiment = manifest.get("experiment", "")
        if names is not None and experiment not in names:
            continue
        why = staleness(experiment, manifest.get("variant", ""), int(manifest.get("seed", -1)),
                        manifest.get("run_id", ""), experiments, store.scale)
        if why is not None:
            stale.append(StaleRun(folder, why.split(" (", 1)[0]))
    return stale


def remove(store: Store, stale: list[StaleRun]) -> tuple[int, list[Path]]:
    """Remove the folders; (how many were removed, the ones a running job holds, left in place)."""
    busy = [run.folder for run in stale if not store.remove_run(run.folder)]
    return len(stale) - len(busy), busy
