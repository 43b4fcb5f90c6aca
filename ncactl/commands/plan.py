"""``--dry-run`` of the protocol commands: what each job would do, without doing it, and a cost estimate.

The action is what :func:`ncactl.protocol.run_jobs` would do with the job now: ``run`` it, ``reuse``
a stored training or one an earlier job of the same call does (a copy), skip it as ``done``, or,
for a cache-only pre-training job, find it ``cached``. The estimate is the median wall time of the
stored runs most like the job, which ran on the machines their manifests name: first the done runs
of the same experiment and variant at the same scale and code version (a copy counts with the wall
time of the training it copies, which its manifest keeps), else the trained (not copied) runs of
the same environment, control, architecture and pre-training method at that scale, else those of
the same environment, control and architecture (whatever their pre-training). A job whose
own earlier try is stored as a failure that a rerun repeats (same run id; a failed pre-training gate
or a divergence) is a retry, priced from that try instead: a run is deterministic, so a retry fails
again the same way, a divergence in its time. A failed gate whose attempts are all still cached is
priced at 0 s: its rerun reads them and fails in seconds, however long the try that computed them took.
A DDQN job with a checkpoint of its run id resumes from it, and is priced at its own pace: the
checkpoint's training seconds per step times the steps left (its pre-training is cached by then).
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import dataclass
from pathlib import Path

from ncactl.options import ProtocolOptions
from ncactl.protocol import (
    Job,
    PretrainingFailed,
    _pretraining_cached,
    gate,
    job_checkpoint,
    protocol_jobs,
    split_duplicates,
)
from ncactl.records import TrainingDiverged, no_progress
from ncactl.specs import Experiments, SpecError, load_experiments
from ncactl.store import CODE_VERSION, FULL_SCALE, Store, scale_suffix

REPEATED_FAILURES = (f"{PretrainingFailed.__name__}:", f"{TrainingDiverged.__name__}:")
"""Stored failure reasons a rerun repeats: every gate attempt is cached, and a diverging run starts over."""


CACHED_GATE = "cached failing gate"
"""The source of a retry's estimate when its gate's attempts are all cached and fail (priced 0 s)."""

CHECKPOINT = "checkpoint"
"""The source of a resumed job's estimate: the rest of its steps at its checkpoint's pace."""


@dataclass(frozen=True)
class PlannedJob:
    job: Job
    action: str  # "run", "reuse", "done", "cached"


@dataclass(frozen=True)
class Estimate:
    seconds: float
    runs: int
    source: str  # which stored runs it is the median of, in words
    retry: bool = False  # priced from the job's own failed try


def plan(jobs: list[Job], store: Store, *, force: bool = False, skip_failed: bool = False) -> list[PlannedJob]:
    """Each job's action (module doc) in the order the jobs would be handled: originals, then copies."""
    first, later = split_duplicates(jobs)
    planned = [PlannedJob(job, _action(job, store, force, skip_failed)) for job in first]
    originals = {p.job.name: p.action for p in planned}
    for job, original in later:
        action = _action(job, store, force, skip_failed)
        if action == "run" and originals[original.name] == "run":
            action = "reuse"  # trained by its original in this call, then copied
        planned.append(PlannedJob(job, action))
    return planned


def _action(job: Job, store: Store, force: bool, skip_failed: bool) -> str:
    """What :func:`ncactl.protocol.run_locked` does with the job, given what is stored now."""
    scaled = Store(store.root, job.scale)
    if job.cache_only:  # a cached pre-training is never recomputed, forced or not (it is deterministic)
        return "cached" if _pretraining_cached(job, scaled) else "run"
    if not force and scaled.is_done(job.spec, job.seed, count_failed=skip_failed):
        return "done"
    if not force and scaled.find_training(job.spec, job.seed) is not None:
        return "reuse"
    return "run"


def _trained_runs(store: Store) -> list[dict]:
    """(experiment, variant, kind, wall_s, copied) of every done run of this scale and CODE_VERSION; a
    copy's wall_s is its training's (:meth:`Store.reuse_run` keeps it)."""
    rows = []
    for folder in store.run_folders():
        manifest = store.manifest(folder)
        if not manifest or manifest.get("status") != "done" \
                or manifest.get("code_version") != CODE_VERSION or not manifest.get("wall_s"):
            continue
        summary = manifest.get("summary", {})
        rows.append({"experiment": manifest["experiment"], "variant": manifest["variant"],
                     "kind": (summary.get("env"), summary.get("control"), summary.get("arch"), summary.get("pretrain")),
                     "wall_s": float(manifest["wall_s"]), "copied": bool(manifest.get("reused_from"))})
    return rows


def estimate(job: Job, trained: list[dict]) -> Estimate | None:
    """The median wall time of the stored runs most like ``job`` (module doc), or None when none is.

    A cache-only pre-training job is priced from pre-training runs only (control ``none``)."""
    spec = job.spec
    same = [r["wall_s"] for r in trained if (r["experiment"], r["variant"]) == (spec.experiment, spec.variant)]
    if same and not job.cache_only:
        return Estimate(statistics.median(same), len(same), f"{spec.experiment}/{spec.variant}")
    control = "none" if spec.stage != "train" or job.cache_only else spec.control
    kind = (spec.env.id, control, spec.arch, spec.pretrain.method)
    for width, what in ((4, ""), (3, ", any pre-training")):
        alike = [r["wall_s"] for r in trained if r["kind"][:width] == kind[:width] and not r["copied"]]
        if alike:
            return Estimate(statistics.median(alike), len(alike), " / ".join(map(str, kind[:width])) + f" runs{what}")
    return None


def failed_try(job: Job, store: Store) -> Estimate | None:
    """The wall time of the job's own earlier try when it is stored as failed (same run id) in a way
    a rerun repeats (a failed gate, a divergence), else None: any other failure resumes from its
    checkpoint, so its try's time says nothing about the rest."""
    if job.cache_only:
        return None
    manifest = store.stored_manifest(job.spec, job.seed) or {}
    reason = str(manifest.get("reason", ""))
    if manifest.get("status") != "failed" or not reason.startswith(REPEATED_FAILURES) or not manifest.get("wall_s"):
        return None
    if reason.startswith(REPEATED_FAILURES[0]) and fails_at_cached_gate(job, store):
        return Estimate(0.0, 1, CACHED_GATE, retry=True)
    return Estimate(float(manifest["wall_s"]), 1, "failed try", retry=True)


def resumed_try(job: Job, store: Store) -> Estimate | None:
    """The time a DDQN job's checkpoint (same run id) says is left, at the pace it trained so far, or
    None without one."""
    checkpoint = job_checkpoint(job, store)
    saved = checkpoint.load() if checkpoint is not None else None
    if saved is None:
        return None
    step, steps = int(saved["step"]), job.spec.ddqn.steps
    return Estimate(float(saved["wall_s"]) * (steps - step) / step, 1, CHECKPOINT)


def fails_at_cached_gate(job: Job, store: Store) -> bool:
    """Whether a gated training has every attempt its gate needs cached and none of them passes:
    then it fails at the gate in seconds, computing nothing."""
    if not job.spec.pretrain.gated or job.spec.stage != "train":
        return False
    try:
        gate(job, store, no_progress, computed=False)
    except PretrainingFailed:
        return True
    return False


def estimates(planned: list[PlannedJob], store: Store) -> dict[str, Estimate | None]:
    """Job name -> its estimate, for every job to ``run`` (each scale's stored runs read once)."""
    trained: dict[str, list[dict]] = {}
    out = {}
    for item in planned:
        if item.action != "run":
            continue
        scale = item.job.scale
        scaled = Store(store.root, scale)
        if scale not in trained:
            trained[scale] = _trained_runs(scaled)
        out[item.job.name] = (failed_try(item.job, scaled) or resumed_try(item.job, scaled)
                              or estimate(item.job, trained[scale]))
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
                               "retries": 0, "retry_hours": 0.0, "cached_gates": 0, "resumes": 0,
                               "resume_hours": 0.0, "source": ""})
        row[item.action] += 1
        if item.action == "run":
            guess = found.get(item.job.name)
            if guess is None:
                row["unestimated"] += 1
                continue
            row["hours"] += guess.seconds / 3600
            if guess.retry:
                row["retries"] += 1
                row["retry_hours"] += guess.seconds / 3600
                row["cached_gates"] += guess.source == CACHED_GATE
            elif guess.source == CHECKPOINT:
                row["resumes"] += 1
                row["resume_hours"] += guess.seconds / 3600
            else:
                row["source"] = f"median {guess.seconds / 60:.1f} min of {guess.runs} stored {guess.source}"
    for row in rows.values():
        if row["resumes"]:
            resumed = (f"{row['resumes']} resuming from checkpoints "
                       f"({_duration(row['resume_hours'] * 3600)} left at their own pace)")
            row["source"] = _joined(row["source"], resumed)
        if row["retries"]:
            cached = row["cached_gates"]
            took = ("0 s: their gates' attempts are cached and fail" if cached == row["retries"] else
                    f"{_duration(row['retry_hours'] * 3600)} as they took"
                    + (f" ({cached} at a cached failing gate, 0 s)" if cached else ""))
            retried = (f"{row['retries']} retr{'y' if row['retries'] == 1 else 'ies'} of failed tries, {took} "
                       "(--skip-failed skips them)")
            row["source"] = _joined(row["source"], retried)
    return list(rows.values())


def _joined(source: str, more: str) -> str:
    return f"{source}; {more}" if source else more


def _duration(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def plan_lines(names: list[str], experiments: Experiments, options: ProtocolOptions, stage: str | None = None) -> list[str]:
    """The dry run of ``names`` in one call (so trainings shared between them count once): a header,
    one line per experiment and variant, and the totals."""
    jobs = protocol_jobs(experiments, names, options, stage)
    store = Store(options.results, options.scale)
    planned = plan(jobs, store, force=options.force, skip_failed=options.skip_failed)
    rows = summary_rows(planned, estimates(planned, store))
    width = max((len(r["experiment"] + scale_suffix(r["scale"]) + r["variant"]) for r in rows), default=7) + 3
    lines = [f"{'experiment / variant':<{width}} {'run':>4} {'reuse':>5} {'done':>5} {'job hours':>9}  estimated from"]
    for row in rows:
        label = f"{row['experiment']}{scale_suffix(row['scale'])} / {row['variant']}"
        hours = f"{row['hours']:.1f}" if row["run"] > row["unestimated"] else "?" if row["run"] else "-"
        source = row["source"] + (f"; {row['unestimated']} unknown" if row["unestimated"] and row["source"] else "")
        lines.append(f"{label:<{width}} {row['run']:>4} {row['reuse']:>5} {row['done'] + row['cached']:>5} {hours:>9}  "
                     f"{source or ('no stored run of this kind' if row['unestimated'] else '')}")
    total, unknown = sum(r["hours"] for r in rows), sum(r["unestimated"] for r in rows)
    workers = max(options.workers, 1)
    lines.append(f"dry run, nothing started: {sum(r['run'] for r in rows)} jobs to run (~{total:.1f} job hours"
                 f"{f', {unknown} without a stored run to estimate from' if unknown else ''}; about "
                 f"{total / workers:.1f} h of wall time on {workers} worker(s)), "
                 f"{sum(r['reuse'] for r in rows)} to copy, {sum(r['done'] + r['cached'] for r in rows)} already done. "
                 "Estimates are medians of stored runs' wall times, or a checkpoint's pace, on the machines that ran them.")
    return lines


def main(argv: list[str] | None = None) -> int:
    """``make plan``: the dry run of every experiment of the spec file (or the named ones) in one call."""
    parser = argparse.ArgumentParser(description="what make reproduce would run, copy or skip, and its estimated cost")
    parser.add_argument("names", nargs="*", help="experiments (default: every experiment of the file, in its order)")
    parser.add_argument("--experiments", type=Path, default=Path("experiments.yaml"))
    parser.add_argument("--scale", default=FULL_SCALE)
    parser.add_argument("--results", type=Path, default=Path("results"))
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)
    try:
        experiments = load_experiments(args.experiments)
        options = ProtocolOptions(results=args.results, scale=args.scale, workers=args.workers)
        lines = plan_lines(args.names or experiments.names, experiments, options)
    except SpecError as error:
        raise SystemExit(f"error: {error}") from error
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
