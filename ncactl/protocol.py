"""Experiments x variants x seeds -> jobs, and the executors that run them (docs/design.md).

A job is (experiment, variant, seed) with its fully resolved spec. ``run_job`` does one job end
to end: pre-training (from the content-hashed cache when another job already computed it;
success-gated attempts for the methods the spec gates, :func:`gate`), control training, per-run
metrics, and an atomic commit of the run folder. Jobs run in this
process, in a local process pool (one torch thread per worker), or as Ray tasks; the result of a
job depends only on its spec and seed, never on the executor.

A stored failure is not "done": a rerun retries it (``skip_failed`` keeps it). SIGINT / SIGTERM
stop a protocol at once (:mod:`ncactl.interrupts`): nothing more is scheduled, the jobs in flight
are abandoned without a trace, and :class:`~ncactl.interrupts.Interrupted` says what is stored.
"""

from __future__ import annotations

import io
import math
import multiprocessing
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ncactl import interrupts, pretrain_success, records
from ncactl.checkpoint import Checkpoint, CheckpointMismatch
from ncactl.ddqn import train_ddqn
from ncactl.es import train_es
from ncactl.evaluate import curve_metrics, run_episodes
from ncactl.machine import machine_info
from ncactl.nca import build_nca
from ncactl.options import CHECKPOINT_EVERY_S, Device, ProtocolOptions
from ncactl.pretrain import pretrain
from ncactl.seeding import attempt_seed, episode_seeds, numpy_rng
from ncactl.specs import Experiments, RunSpec, load_experiments
from ncactl.store import (
    FULL_SCALE,
    RunRecorder,
    Store,
    git_commit,
    pretrain_key,
    run_id,
    scale_suffix,
    training_key,
)


@dataclass(frozen=True)
class Job:
    """One (experiment, variant, seed). ``cache_only``: pre-train into the cache and commit no run
    folder (``ncactl pretrain`` of a train experiment, whose run folder belongs to ``ncactl train``).
    ``device``: where its tensors live (``cpu`` or ``cuda``); not part of the run's identity.
    ``checkpoint_every``: seconds between a DDQN training's checkpoints (0: none saved)."""
    spec: RunSpec
    seed: int
    scale: str = FULL_SCALE
    cache_only: bool = False
    device: str = "cpu"
    checkpoint_every: float = CHECKPOINT_EVERY_S

    @property
    def name(self) -> str:
        name = f"{self.spec.experiment}{scale_suffix(self.scale)}/{self.spec.variant}/seed={self.seed}"
        return f"{name} (pre-training)" if self.cache_only else name


@dataclass
class Outcome:
    job: str
    status: str  # "done", "failed", "skipped" (already done), "busy" (another process holds it),
    #              "reused" (the same training was done under another experiment / variant: copied)
    reason: str = ""
    wall_s: float = 0.0


@dataclass
class ProtocolSummary:
    outcomes: list[Outcome] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def expand(experiments: Experiments, names: list[str], *, scale: str, seeds: int | None = None,
           seed: int | None = None, variants: list[str] | None = None) -> list[Job]:
    """Jobs of the named experiments: every variant (or the given ones) x seeds, seed-major, so a
    protocol stopped part-way has the same seeds of every variant (a comparable partial table)."""
    jobs = []
    for name in names:
        entry = experiments.entry(name)
        specs = [experiments.resolve(name, variant, scale) for variant in variants or entry.variants]
        count = max(spec.seeds for spec in specs)
        chosen = [seed] if seed is not None else range(seeds if seeds is not None else count)
        jobs.extend(Job(spec, k, scale) for k in chosen for spec in specs
                    if seed is not None or seeds is not None or k < spec.seeds)
    return jobs


class ProtocolError(RuntimeError):
    """A protocol that cannot start on this machine (no CUDA GPU for ``--device cuda``)."""


def protocol_jobs(experiments: Experiments, names: list[str], options: ProtocolOptions,
                  stage: str | None = None) -> list[Job]:
    """The jobs a protocol command runs. ``stage="pretrain"`` (``ncactl pretrain``): a train
    experiment's jobs only fill the pre-training cache (``Job.cache_only``)."""
    jobs = expand(experiments, names, scale=options.scale, seeds=options.seeds, seed=options.seed,
                  variants=list(options.variants) if options.variants else None)
    return [replace(job, cache_only=stage == "pretrain" and job.spec.stage == "train", device=options.device.value,
                    checkpoint_every=options.checkpoint_every)
            for job in jobs]


def run_protocol(experiments: Experiments | str | Path, names: list[str], options: ProtocolOptions = ProtocolOptions(),
                 stage: str | None = None, *, on_start: Callable[[list[Job]], None] = lambda jobs: None,
                 on_outcome: Callable[[Outcome], None] = lambda outcome: None,
                 progress: records.Progress = records.no_progress) -> ProtocolSummary:
    """Run the named experiments as ``ncactl train`` (``stage="pretrain"``: ``ncactl pretrain``) does.

    ``experiments``: the parsed spec file, or its path. ``on_start(jobs)`` is called once the jobs
    are known and the store is writable, before any runs. The MLflow mirror is not brought level
    here (:func:`ncactl.store.mirror_to_mlflow`, which the CLI calls after, unless ``--no-mlflow``).
    Example: ``run_protocol("experiments.yaml", ["table3"], ProtocolOptions(scale="smoke", seed=0))``.

    Raises:
        SpecError: an unknown experiment, variant or scale, or a bad spec file.
        StoreError: the results directory cannot be written.
        ProtocolError: ``device`` cuda without a CUDA GPU.
        interrupts.Interrupted: SIGINT / SIGTERM arrived (:func:`run_jobs`).
    """
    if options.device == Device.cuda and not torch.cuda.is_available():
        raise ProtocolError("--device cuda: no CUDA GPU is available on this machine (torch.cuda.is_available() is False)")
    if not isinstance(experiments, Experiments):
        experiments = load_experiments(experiments)
    jobs = protocol_jobs(experiments, names, options, stage)
    store = Store(options.results, options.scale)
    store.ensure_writable()
    on_start(jobs)
    return run_jobs(jobs, store, workers=options.workers, backend=options.backend.value,
                    ray_address=options.ray_address, force=options.force, skip_failed=options.skip_failed,
                    on_outcome=on_outcome, progress=progress)


# ---------------------------------------------------------------------- one job

def _tensor_bytes(payload: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


class PretrainingFailed(RuntimeError):
    """No attempt of a success-gated pre-training passed; ``info`` is the last attempt's."""

    def __init__(self, message: str, info: dict):
        super().__init__(message)
        self.info = info


def ensure_pretrained(job: Job, store: Store, progress: records.Progress, attempt: int = 0) -> Path:
    """The cache folder of pre-training ``attempt`` of the job (sub-seed ``attempt_seed``), computed
    once per content hash. Its info holds the success measures (:mod:`ncactl.pretrain_success`)."""

    seed = attempt_seed(job.seed, attempt)
    start = None
    if job.spec.pretrain.start == "implicit":  # the implicit stage first: its own cache entry, same sub-seed
        stage = replace(job, spec=job.spec.model_copy(update={"pretrain": job.spec.pretrain.start_stage()}))
        start = torch.load(store.pretrain_weights(ensure_pretrained(stage, store, progress, attempt)), weights_only=True)
    key = pretrain_key(job.spec, seed)
    with store.pretrain_lock(key):
        cached = store.cached_pretrain(key)
        if cached is None:
            inner = RunRecorder()
            result = pretrain(job.spec, seed, inner.logger("pretrain"), progress, device=job.device, start=start)
            info = {"final_xi": result.final_xi, "final_loss": result.final_loss,
                    "measures": pretrain_success.measure_state(job.spec, seed, result.state), "seed": seed,
                    "nonfinite_replaced": result.nonfinite_replaced, "key": key,
                    "method": job.spec.pretrain.method, "machine": machine_info()}
            cached = store.commit_pretrain(key, _tensor_bytes(result.state), inner.metrics_frame(), info)
    return cached


def attempt_info(job: Job, store: Store, cached: Path, attempt: int) -> dict:
    """A cached attempt's info, judged by the job's success test (``succeeded``, ``criteria``).

    Entries cached before the success test existed lack its measures: they are measured here
    from the stored weights (deterministic, the weights untouched) and not written back.
    """
    info = store.pretrain_info(cached)
    if "measures" not in info:
        state = torch.load(store.pretrain_weights(cached), weights_only=True)
        info["measures"] = pretrain_success.measure_state(job.spec, attempt_seed(job.seed, attempt), state)
    test = pretrain_success.judge(info["measures"], job.spec)
    info.update(succeeded=test.succeeded, criteria=test.passed, failures=test.failures(), attempt=attempt)
    return info


def gate(job: Job, store: Store, progress: records.Progress, *, computed: bool = True) -> tuple[Path, dict] | None:
    """The pre-training a job starts from, success-gated (docs/method.md section 3).

    A gated method (``pretrain.gated``) tries attempts 0..M-1 (M = ``pretrain.attempts``) and
    takes the first that passes; another method takes attempt 0 whether it passed or not. Every
    attempt is cached. ``computed=False``: compute nothing, None when an attempt it needs is not cached.

    Returns:
        (cache folder, info with ``attempt`` and ``attempts`` = how many were tried).
    Raises:
        PretrainingFailed: a gated control training (stage ``train``) with no passing attempt. A
            gated pre-training experiment (stage ``pretrain``) returns its last attempt instead: the
            failure is its measurement.
    """
    p = job.spec.pretrain
    count = p.attempts if p.gated else 1
    for attempt in range(count):
        cached = (ensure_pretrained(job, store, progress, attempt) if computed
                  else store.cached_pretrain(pretrain_key(job.spec, attempt_seed(job.seed, attempt))))
        if cached is None:
            return None
        info = {**attempt_info(job, store, cached, attempt), "attempts": attempt + 1}
        if info["succeeded"] or not p.gated:
            return cached, info
    if job.spec.stage == "train":
        raise PretrainingFailed(f"no pre-training attempt of {count} passed the success test "
                                f"(attempt {count - 1}: {info['failures']})", info)
    return cached, info


def pretrained_state(job: Job, store: Store, recorder: RunRecorder,
                     progress: records.Progress) -> tuple[dict, dict]:
    """The job's pre-trained weights from the cache (:func:`gate`); its metrics go to ``recorder``.

    Returns:
        (state dict of the NCA parameters, info with final_xi / succeeded / attempts / cache key).
        Method ``none``: the fresh network of the run's ``init`` stream and an empty info; nothing cached.
    """
    if job.spec.pretrain.method == "none":
        return build_nca(job.spec, job.seed).snapshot(), {}
    cached, info = gate(job, store, progress)
    metrics = store.pretrain_metrics(cached)
    recorder.metrics.extend(metrics.itertuples(index=False, name=None))
    state = torch.load(store.pretrain_weights(cached), weights_only=True)
    return state, info


def run_summary(spec: RunSpec, curve_steps: list[int], curve_scores: list[float],
                pretrain_info: dict) -> dict:
    """Per-run metrics stored in the manifest and read by the report."""
    summary = curve_metrics(np.asarray(curve_steps), np.asarray(curve_scores), spec.env.id)
    summary.update(env=spec.env.id, arch=spec.arch, pretrain=spec.pretrain.method,
                   control=spec.control if spec.stage == "train" else "none",
                   pretrain_xi=pretrain_info.get("final_xi"), pretrain_loss=pretrain_info.get("final_loss"),
                   pretrain_succeeded=pretrain_info.get("succeeded"),
                   pretrain_attempts=pretrain_info.get("attempts"), pretrain_attempt=pretrain_info.get("attempt"))
    for name, value in pretrain_info.get("measures", {}).items():  # the success test (pretrain_success)
        if name != "xi":  # xi is final_xi: the same protocol on the same weights
            summary[f"pretrain_{name}"] = value
        summary[f"pretrain_{name}_ok"] = pretrain_info["criteria"][name]
    return summary


def final_lattice(spec: RunSpec, seed: int, state: dict) -> pd.DataFrame:
    """The lattice at the end of one greedy episode (at most 500 steps) of the best weights.

    Returns:
        long frame: channel, row, col, value (for the report's Figs. 7 / 15).
    """
    nca = build_nca(spec, seed, state)
    seeds = episode_seeds(numpy_rng(seed, "lattice_episode"), 1, evaluation=True).reshape(1, 1)
    episode = run_episodes(nca.stacked(), nca, spec.env.id, seeds, min(500, spec.env.max_steps),
                           record_frames=True)
    lattice = episode.frames[-1].numpy()
    c, h, w = lattice.shape
    grid = np.indices((c, h, w)).reshape(3, -1)
    return pd.DataFrame({"channel": grid[0], "row": grid[1], "col": grid[2], "value": lattice.reshape(-1).astype(np.float64)})


def job_checkpoint(job: Job, store: Store) -> Checkpoint | None:
    """The checkpoint of a DDQN job (one file per job and device; None for other jobs). With
    ``checkpoint_every`` 0 it saves nothing, but a checkpoint left by an earlier run is still
    resumed and deleted with the others."""
    if job.spec.stage != "train" or job.spec.control != "ddqn":
        return None
    return Checkpoint(store.checkpoint_file(job.spec, job.seed, job.device),
                      key=f"{run_id(job.spec, job.seed)}/{job.device}",
                      every_s=job.checkpoint_every or math.inf, facts={"commit": git_commit()})


def execute(job: Job, store: Store, progress: records.Progress = records.no_progress) -> Outcome:
    """Run one job and commit its run folder (done or failed). Never raises for a job failure."""
    spec, started = job.spec, time.time()
    recorder = RunRecorder()
    checkpoint = job_checkpoint(job, store)
    try:
        state, info = pretrained_state(job, store, recorder, progress)
        model = {"spec": spec.model_dump(mode="json"), "state": state}
        if spec.stage == "pretrain":
            summary = run_summary(spec, [], [], info)
        else:
            if spec.control == "ddqn":
                result = train_ddqn(spec, job.seed, state, recorder.logger("train"), progress, device=job.device,
                                    checkpoint=checkpoint)
            else:
                result = train_es(spec, job.seed, state, recorder.logger("train"), progress, device=job.device)
            for row in result.evals:  # records.EvalRow
                recorder.add_eval("validation", *row)
            summary = run_summary(spec, result.curve_steps, result.curve_scores, info)
            if result.resumed_from:
                summary["resumed_from"] = result.resumed_from
            model.update(state=result.state, best_state=result.best_state)
            if spec.nca.network == "nca":  # the mlp control has no lattice to show
                recorder.tables["lattice"] = final_lattice(spec, job.seed, result.best_state)
        earlier_s = summary["resumed_from"][-1]["wall_s"] if summary.get("resumed_from") else 0.0
        store.commit_run(spec, job.seed, recorder, status="done", started=started,
                         model=_tensor_bytes(model), summary=summary, machine=machine_info(), earlier_s=earlier_s)
        if checkpoint is not None:
            checkpoint.discard()
        return Outcome(job.name, "done", wall_s=time.time() - started)
    except Exception as error:  # a job's failure is stored, never allowed to stop the protocol
        _raise_if_interrupted(error)
        reason = f"{type(error).__name__}: {error}"
        detail = traceback.format_exc(limit=3)
        info = error.info if isinstance(error, PretrainingFailed) else {}
        store.commit_run(spec, job.seed, recorder, status="failed", reason=reason, started=started,
                         summary={"traceback": detail, **run_summary(spec, [], [], info)}, machine=machine_info())
        if checkpoint is not None and isinstance(error, records.TrainingDiverged | CheckpointMismatch):
            checkpoint.discard()  # deterministic, or unusable: the rerun starts over; other failures resume
        return Outcome(job.name, "failed", reason, time.time() - started)


def cache_pretraining(job: Job, store: Store, progress: records.Progress = records.no_progress) -> Outcome:
    """Fill the pre-training cache for a job, committing no run folder; "skipped" when cached.

    The cache is content-hashed and deterministic, so ``--force`` does not recompute it.
    """
    if _pretraining_cached(job, store):
        return Outcome(job.name, "skipped")
    started = time.time()
    try:
        gate(job, store, progress)
    except PretrainingFailed as error:  # every attempt is cached: the failure is the run's, not the cache's
        return Outcome(job.name, "done", f"{error}", time.time() - started)
    except Exception as error:  # like ``execute``: a failure is reported, the other jobs go on
        _raise_if_interrupted(error)
        return Outcome(job.name, "failed", f"{type(error).__name__}: {error}", time.time() - started)
    return Outcome(job.name, "done", wall_s=time.time() - started)


def _pretraining_cached(job: Job, store: Store) -> bool:
    """Whether every attempt the job's gate needs is cached (always, for method ``none``)."""
    if job.spec.pretrain.method == "none":
        return True
    try:
        return gate(job, store, records.no_progress, computed=False) is not None
    except PretrainingFailed:
        return True


def _raise_if_interrupted(error: Exception) -> None:
    """A job that fails after SIGINT / SIGTERM failed because of it: never store that failure."""
    signum = interrupts.received()
    if signum is not None:
        raise interrupts.Interrupted(signum) from error


def run_locked(job: Job, store_root: str, force: bool,
               progress: records.Progress = records.no_progress, reuse: bool | None = None,
               skip_failed: bool = False) -> Outcome:
    """Run a job unless it is done or another process holds it (the unit every executor calls).

    A job stored as failed runs again unless ``skip_failed``; when it fails again with the same
    reason, the outcome says so (a diverging model fails deterministically). With ``reuse``
    (default: unless forced) a job whose training is stored under another experiment / variant
    copies that run folder instead of training again. A copy is not refreshed when its source is
    later rerun with ``--force``; force the copy's experiment too.
    """
    torch.set_num_threads(1)
    store = Store(store_root, job.scale)
    if job.cache_only:
        return cache_pretraining(job, store, progress)
    lock = store.job_lock(job.spec, job.seed)
    try:
        lock.acquire(timeout=0)
    except Exception:
        return Outcome(job.name, "busy")
    try:
        if not force and store.is_done(job.spec, job.seed, count_failed=skip_failed):
            return Outcome(job.name, "skipped")
        earlier = store.manifest(store.run_dir(job.spec.experiment, job.spec.variant, job.seed)) \
            if store.stored_status(job.spec, job.seed) == "failed" else None
        reuse = not force if reuse is None else reuse
        source = store.find_training(job.spec, job.seed) if reuse else None
        if source is not None:
            try:
                store.reuse_run(job.spec, job.seed, source, time.time())
                return Outcome(job.name, "reused")
            except OSError:  # the source moved under us (rerun elsewhere with --force): train instead
                pass
        outcome = execute(job, store, progress)
        if earlier and outcome.status == "failed" and outcome.reason == earlier.get("reason"):
            outcome.reason += " (failed again, as the stored run did: the failure is deterministic)"
        return outcome
    finally:
        lock.release()


# ---------------------------------------------------------------------- executors

def run_jobs(jobs: list[Job], store: Store, *, workers: int = 1, backend: str = "local",
             ray_address: str | None = None, force: bool = False, skip_failed: bool = False,
             on_outcome: Callable[[Outcome], None] = lambda outcome: None,
             progress: records.Progress = records.no_progress) -> ProtocolSummary:
    """Run jobs, skipping finished ones; failures are stored and the rest go on.

    A job whose training (``store.training_key``) another job of this call or an earlier run
    already does is not trained again: the first runs, and the others copy its folder after.
    A job stored as failed runs again unless ``skip_failed``.

    Raises:
        interrupts.Interrupted: SIGINT / SIGTERM arrived. No job was started after it, the jobs in
            flight were abandoned (pool workers terminated) with nothing stored for them, their
            partial folders removed; the exception counts what is stored and what a rerun runs.
    """
    store.ensure_writable()
    store.clean_partial()
    summary = ProtocolSummary()
    root = str(store.root)
    first, later = split_duplicates(jobs)
    with interrupts.interruptible():
        try:
            if backend == "ray":
                _run_ray(first, root, force, skip_failed, ray_address, workers, summary, on_outcome)
            elif workers <= 1:
                for job in first:
                    _record(summary, on_outcome, run_locked(job, root, force, progress, skip_failed=skip_failed))
            else:
                _run_pool(first, root, force, skip_failed, workers, summary, on_outcome)
            status = {o.job: o.status for o in summary.outcomes}
            for job, original in later:  # copies of what ``first`` just trained (with --force: retrained), here
                if status[original.name] in ("failed", "busy"):  # never retrain serially what the pool could not finish
                    why = "failed" if status[original.name] == "failed" else "is held by another process"
                    _record(summary, on_outcome, Outcome(job.name, status[original.name], f"same training as {original.name}, which {why}"))
                    continue
                _record(summary, on_outcome, run_locked(job, root, force, reuse=True, skip_failed=skip_failed))
        except interrupts.Interrupted as stop:
            store.clean_partial()  # every writer is gone: their temporaries are leftovers now
            stored = sum(_stored(job, store, skip_failed) for job in jobs)
            raise interrupts.Interrupted(stop.signum, done=stored, not_started=len(jobs) - stored) from None
    return summary


def _stored(job: Job, store: Store, skip_failed: bool) -> bool:
    """Whether a rerun would skip this job: its result (run folder, or cache entry) is stored."""
    if job.cache_only:
        return _pretraining_cached(job, store)
    return Store(store.root, job.scale).is_done(job.spec, job.seed, count_failed=skip_failed)


def _run_pool(jobs: list[Job], root: str, force: bool, skip_failed: bool, workers: int,
              summary: ProtocolSummary, on_outcome: Callable[[Outcome], None]) -> None:
    """Jobs in a local process pool; on Interrupted, cancel the queue and terminate the workers."""
    pool = ProcessPoolExecutor(max_workers=workers, initializer=interrupts.worker_init)
    try:
        futures = [pool.submit(run_locked, job, root, force, skip_failed=skip_failed) for job in jobs]
        for future in as_completed(futures):
            _record(summary, on_outcome, future.result())
    except interrupts.Interrupted:
        pool.shutdown(wait=False, cancel_futures=True)
        for worker in multiprocessing.active_children():  # the pool's workers: abandon their jobs
            worker.terminate()
        for worker in multiprocessing.active_children():
            worker.join()
        raise
    finally:
        pool.shutdown(wait=True)


def split_duplicates(jobs: list[Job]) -> tuple[list[Job], list[tuple[Job, Job]]]:
    """(the first job of every training, (job, its first job) for each job repeating a training)."""
    originals: dict[tuple[str, str], Job] = {}
    first, later = [], []
    for job in jobs:
        original = originals.setdefault((job.scale, training_key(job.spec, job.seed)), job)
        if original is job:
            first.append(job)
        else:
            later.append((job, original))
    return first, later


def _record(summary: ProtocolSummary, on_outcome: Callable[[Outcome], None], outcome: Outcome) -> None:
    summary.outcomes.append(outcome)
    on_outcome(outcome)


def _run_ray(jobs, root, force, skip_failed, address, workers, summary, on_outcome) -> ProtocolSummary:
    try:
        import ray
    except ImportError:
        raise RuntimeError("the ray backend needs the 'ray' extra: pip install 'ncactl[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = {"address": address} if address else {"num_cpus": max(1, workers), "include_dashboard": False}
        ray.init(**kwargs, log_to_driver=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    task = ray.remote(num_cpus=1)(run_locked)
    pending = [task.remote(job, root, force, skip_failed=skip_failed) for job in jobs]
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            _record(summary, on_outcome, ray.get(ready[0]))
    except interrupts.Interrupted:
        for ref in pending:  # force: kill the worker processes of the jobs in flight
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
    return summary
