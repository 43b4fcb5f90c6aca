"""``--dry-run`` of the protocol commands: what each job would do, without doing it, and a cost estimate.

The action is what :func:`ncactl.protocol.run_jobs` would do with the job now: ``run`` it, ``reuse``
a stored training or one an earlier job of the same call does (a copy), skip it as ``done``, or,
for a cache-only pre-training job, find it ``cached``. The estimate is the median wall time of the
stored runs most like the job, which ran on the machines their manifests name: first the trained
(not copied) done runs of the same experiment and variant at the same scale and code version, else
those of the same environment, control, architecture and pre-training method at that scale, else
those of the same environment, control and architecture (whatever their pre-training).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

from ncactl.protocol import Job, _pretraining_cached, split_duplicates
from ncactl.store import CODE_VERSION, Store


@dataclass(frozen=True)
class PlannedJob:
    job: Job
    action: str  # "run", "reuse", "done", "cached"


@dataclass(frozen=True)
class Estimate:
    seconds: float
    runs: int
    source: str  # which stored runs it is the median of, in words


def plan(jobs: list[Job], store: Store, *, force: bool = False, skip_failed: bool = False) -> list[PlannedJob]:
    """Each job's action (module doc) in the order the jobs would be handled: originals, then copies."""
    first, later = split_duplicates(jobs)
    planned = []
    for job in first:
        scaled = Store(store.root, job.scale)
        if job.cache_only:
            action = "cached" if not force and _pretraining_cached(job, scaled) else "run"
        elif not force and scaled.is_done(job.spec, job.seed, count_failed=skip_failed):
            action = "done"
        elif not force and scaled.find_training(job.spec, job.seed) is not None:
            action = "reuse"
        else:
            action = "run"
        planned.append(PlannedJob(job, action))
    for job, _original in later:
        done = not force and Store(store.root, job.scale).is_done(job.spec, job.seed, count_failed=skip_failed)
        planned.append(PlannedJob(job, "done" if done else "reuse"))
    return planned


def _trained_runs(store: Store) -> list[dict]:
    """(experiment, variant, kind, wall_s) of every done run of this scale and CODE_VERSION that trained itself."""
    rows = []
    for folder in store.run_folders():
        manifest = store.manifest(folder)
        if not manifest or manifest.get("status") != "done" or manifest.get("reused_from") \
                or manifest.get("code_version") != CODE_VERSION or not manifest.get("wall_s"):
            continue
        summary = manifest.get("summary", {})
        rows.append({"experiment": manifest["experiment"], "variant": manifest["variant"],
                     "kind": (summary.get("env"), summary.get("control"), summary.get("arch"), summary.get("pretrain")),
                     "wall_s": float(manifest["wall_s"])})
    return rows


def estimate(job: Job, trained: list[dict]) -> Estimate | None:
    """The median wall time of the stored runs most like ``job`` (module doc), or None when none is."""
    spec = job.spec
    same = [r["wall_s"] for r in trained if (r["experiment"], r["variant"]) == (spec.experiment, spec.variant)]
    if same:
        return Estimate(statistics.median(same), len(same), f"{spec.experiment}/{spec.variant}")
    kind = (spec.env.id, spec.control if spec.stage == "train" else "none", spec.arch, spec.pretrain.method)
    for width, what in ((4, ""), (3, ", any pre-training")):
        alike = [r["wall_s"] for r in trained if r["kind"][:width] == kind[:width]]
        if alike:
            return Estimate(statistics.median(alike), len(alike), " / ".join(map(str, kind[:width])) + f" runs{what}")
    return None


def estimates(planned: list[PlannedJob], store: Store) -> dict[str, Estimate | None]:
    """Job name -> its estimate, for every job to ``run`` (each scale's stored runs read once)."""
    trained: dict[str, list[dict]] = {}
    out = {}
    for item in planned:
        if item.action != "run":
            continue
        scale = item.job.scale
        if scale not in trained:
            trained[scale] = _trained_runs(Store(store.root, scale))
        out[item.job.name] = estimate(item.job, trained[scale])
    return out


def summary_rows(planned: list[PlannedJob], found: dict[str, Estimate | None]) -> list[dict]:
    """One row per (experiment, scale, variant): how many jobs take each action, and the jobs to run's
    estimated job hours (those with an estimate) with where the estimate comes from."""
    rows: dict[tuple[str, str, str], dict] = {}
    for item in planned:
        spec = item.job.spec
        row = rows.setdefault((spec.experiment, item.job.scale, spec.variant),
                              {"experiment": spec.experiment, "scale": item.job.scale, "variant": spec.variant,
                               "run": 0, "reuse": 0, "done": 0, "cached": 0, "hours": 0.0, "unestimated": 0,
                               "source": ""})
        row[item.action] += 1
        if item.action == "run":
            guess = found.get(item.job.name)
            if guess is None:
                row["unestimated"] += 1
            else:
                row["hours"] += guess.seconds / 3600
                row["source"] = f"median {guess.seconds / 60:.1f} min of {guess.runs} stored {guess.source}"
    return list(rows.values())
