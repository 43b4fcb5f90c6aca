"""The MLflow mirror: every stored run as one MLflow run, rebuilt from the Parquet store.

Parquet under ``results/`` is the truth (docs/design.md, result store); MLflow is a view for
``mlflow ui``. Per run the mirror writes, in few batched calls:

- tags: experiment, variant, seed, status, scale, run id, training key, commit, code version,
  reused_from (empty when the run was trained, not copied), and the summary's text fields;
- params: the resolved spec, without the blocks of the algorithm it did not run (no ``es.*`` on a
  DDQN run, neither on a pre-training run);
- metrics: the summary (booleans such as ``summary/success`` as 0/1), the validation curve in full
  and every training curve thinned to at most :data:`CURVE_POINTS` evenly spaced points (the whole
  curve stays in the ``metrics.parquet`` artifact);
- start and end times from the manifest;
- the run folder's files as artifacts, under ``mlartifacts/`` beside a SQLite database.

Per run the mirror is a transaction: a run counts as mirrored only once its last write (the
:data:`MIRRORED_TAG`) landed; any other MLflow run with its run id (left RUNNING by a stopped
sync, mirroring an earlier rerun of the job, or a duplicate) is deleted and the run written again.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pandas as pd

from ncactl.specs import flatten
from ncactl.store import Store, read_spec, run_table, scale_suffix

MIRRORED_TAG = "ncactl.mirrored"
"""Set last on a complete MLflow run, to the ``finished`` time of the stored run it mirrors: a run
without it (a sync stopped mid-run) or with another time (the job was rerun) is rewritten."""

CURVE_POINTS = 100
"""Most points per training curve in MLflow. The full curves of the committed store are ~3.4 M rows
(a 17.5 min mirror, 871 MB); thinned to 100 points, its 208 runs take ~30 s of CPU and 44-49 MB.
Validation curves are never thinned."""

KEEP_WHOLE = ("validation/",)
"""Metric prefixes mirrored point for point (few points per run, the curves the tables read)."""

BATCH = 1000
"""MLflow's limit on entities (metrics and params) in one ``log_batch`` call."""

PARAM_BATCH = 100
"""MLflow's limit on params in one ``log_batch`` call."""

RUN_TAGS = ("experiment", "variant", "seed", "status", "scale", "run_id", "training_key",
            "git_commit", "code_version", "reused_from")
"""Manifest fields mirrored as tags (a missing one is mirrored as an empty string)."""

ALGORITHM_BLOCKS = ("ddqn", "es")
"""Spec blocks that apply only to the control algorithm of the same name."""

Progress = Callable[[int, int], None]
"""``progress(done, total)``: called after every run folder the mirror looked at."""


def tracking_uri(store: Store, uri: str | None = None) -> str:
    """The tracking URI to mirror into: ``uri``, or the SQLite database in the results directory."""
    return uri or f"sqlite:///{(store.root / 'mlflow.db').resolve()}"


def artifact_root(uri: str) -> str | None:
    """The absolute artifact root beside a SQLite database (``file:///.../mlartifacts``); None for
    any other tracking store, which keeps its own default."""
    parsed = urlparse(uri)
    if parsed.scheme != "sqlite":
        return None
    database = Path(unquote(parsed.path)).resolve()
    return (database.parent / "mlartifacts").as_uri()


def quiet_third_party(log_file: Path) -> None:
    """Send MLflow's and alembic's log lines (database migrations, ...) to ``log_file``, not the
    terminal: they read like the tool's own errors. Imports mlflow first (its import installs
    its own terminal handler)."""
    import mlflow  # noqa: F401

    handler = logging.FileHandler(log_file)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    for name in ("mlflow", "alembic"):
        logger = logging.getLogger(name)
        for old in logger.handlers:  # MLflow's terminal handler, or the file of an earlier call
            if isinstance(old, logging.FileHandler):
                old.close()
        logger.handlers = [handler]
        logger.propagate = False
        logger.setLevel(logging.INFO)


@functools.cache
def fast_sqlite() -> None:
    """Open every SQLite connection of this process in WAL mode with ``synchronous=NORMAL``.

    MLflow commits once per call; with SQLite's default journal every commit waits for the disk
    (~10 ms here, a third of the mirror's time). WAL keeps the database consistent after a crash;
    at worst the last commits are lost, and the mirror is rebuilt from Parquet anyway.
    """
    import sqlite3

    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    @event.listens_for(Engine, "connect")
    def _pragmas(connection, _record) -> None:
        if isinstance(connection, sqlite3.Connection):
            cursor = connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.close()


def params_of(spec: dict) -> dict[str, str]:
    """The spec flattened to MLflow params, without the blocks of algorithms the run did not use."""
    used = spec.get("control") if spec.get("stage") == "train" else None
    drop = tuple(f"{block}." for block in ALGORITHM_BLOCKS if block != used)
    return {key: str(value)[:6000] for key, value in flatten(spec).items() if not key.startswith(drop)}


def thin(frame: pd.DataFrame, points: int = CURVE_POINTS) -> pd.DataFrame:
    """At most ``points`` evenly spaced rows (first and last kept) of every (stage, key) curve;
    curves whose key starts with one of :data:`KEEP_WHOLE` are kept whole.

    Args:
        frame: metrics rows (stage, step, key, value), each curve in step order.
    """
    curve = pd.factorize(frame["stage"].astype(str) + "\0" + frame["key"].astype(str))[0]
    keep = np.zeros(len(frame), dtype=bool)
    whole = frame["key"].astype(str).str.startswith(KEEP_WHOLE).to_numpy()
    for label in np.unique(curve):
        rows = np.flatnonzero(curve == label)
        if len(rows) > points and not whole[rows[0]]:
            rows = rows[np.unique(np.linspace(0, len(rows) - 1, points).round().astype(int))]
        keep[rows] = True
    return frame[keep].reset_index(drop=True)


def summary_metrics(summary: dict) -> tuple[dict[str, float], dict[str, str]]:
    """Split a manifest summary into numeric metrics (booleans as 0/1, NaN left out) and text tags."""
    metrics, tags = {}, {}
    for key, value in summary.items():
        if isinstance(value, bool):
            metrics[f"summary/{key}"] = float(value)
        elif isinstance(value, int | float):
            if not math.isnan(value):
                metrics[f"summary/{key}"] = float(value)
        elif value is not None:
            tags[f"summary.{key}"] = str(value)
    return metrics, tags


def mirror(store: Store, uri: str, progress: Progress | None = None, only_scale: bool = False) -> int:
    """Add every stored run (every scale, or with ``only_scale`` those of ``store.scale``) that the
    MLflow store lacks, or holds only partly or stale; return how many were written. One process at
    a time (the caller holds the lock)."""
    from mlflow.tracking import MlflowClient

    fast_sqlite()
    client = MlflowClient(tracking_uri=uri)
    root = artifact_root(uri)
    scales = [store] if only_scale else store.scales()
    folders = [(scaled, folder) for scaled in scales for folder in scaled.run_folders()]
    experiments: dict[str, tuple[str, dict[str, list]]] = {}
    written = 0
    for done, (scaled, folder) in enumerate(folders, 1):
        manifest = scaled.manifest(folder)
        if manifest:
            name = f"ncactl/{manifest['experiment']}{scale_suffix(scaled.scale)}"
            if name not in experiments:
                experiments[name] = _experiment(client, name, root)
            experiment_id, existing = experiments[name]
            version = repr(manifest.get("finished"))
            runs = existing.get(manifest["run_id"], [])
            complete = [run for run in runs if run.data.tags.get(MIRRORED_TAG) == version][:1]
            for run in runs:
                if run not in complete:
                    client.delete_run(run.info.run_id)  # partial, stale or a duplicate
            if not complete:
                write_run(client, experiment_id, folder, manifest, version, scaled.scale)
                written += 1
        if progress:
            progress(done, len(folders))
    return written


def _experiment(client, name: str, root: str | None) -> tuple[str, dict[str, list]]:
    """(id, mirrored runs by ncactl run id) of the MLflow experiment ``name``, created when missing."""
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        location = f"{root}/{name.replace('/', '_')}" if root else None
        return client.create_experiment(name, artifact_location=location), {}
    runs: dict[str, list] = {}
    token = None
    while True:
        page = client.search_runs([experiment.experiment_id], max_results=1000, page_token=token)
        for run in page:
            runs.setdefault(run.data.tags.get("run_id"), []).append(run)
        token = page.token
        if not token:
            return experiment.experiment_id, runs


def insert_metrics(client, run_id: str, metrics: list) -> bool:
    """Insert a fresh run's metrics (and its latest value per key) in one SQL transaction.

    ``log_batch`` builds an ORM object per point and commits per 1000 (~0.4 ms a point here: most
    of the mirror's time); a run just created has no metrics yet, so its rows and latest values
    can be written directly into MLflow's ``metrics`` and ``latest_metrics`` tables. Returns False
    (nothing written) when the tracking store is not MLflow's SQLAlchemy store.
    """
    from mlflow.store.tracking.dbmodels.models import SqlLatestMetric, SqlMetric
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

    store = getattr(getattr(client, "_tracking_client", None), "store", None)
    if not isinstance(store, SqlAlchemyStore):
        return False
    rows = {(m.key, m.timestamp, m.step, m.value): None for m in metrics}  # the table's key: no duplicates
    latest: dict[str, tuple] = {}
    for key, timestamp, step, value in rows:
        if key not in latest or (step, timestamp, value) > latest[key][1:]:
            latest[key] = (key, step, timestamp, value)
    records = [{"key": k, "timestamp": t, "step": s, "value": v, "is_nan": False, "run_uuid": run_id}
               for k, t, s, v in rows]
    tops = [{"key": k, "step": s, "timestamp": t, "value": v, "is_nan": False, "run_uuid": run_id}
            for k, s, t, v in latest.values()]
    if records:
        with store.engine.begin() as connection:
            connection.execute(SqlMetric.__table__.insert(), records)
            connection.execute(SqlLatestMetric.__table__.insert(), tops)
    return True


def write_run(client, experiment_id: str, folder: Path, manifest: dict, version: str, scale: str) -> None:
    """One MLflow run from one run folder; the completion tag is the last write."""
    from mlflow.entities import Metric, Param, RunTag
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    spec = read_spec(folder)
    curves = thin(run_table(folder, "metrics"))
    numbers, texts = summary_metrics(manifest.get("summary") or {})
    fields = {**manifest, "scale": manifest.get("scale", scale)}
    tags = {key: str(fields.get(key) or "") for key in RUN_TAGS}
    tags.update(texts)
    tags["mlflow.source.git.commit"] = tags["git_commit"]
    start = int(1000 * manifest.get("started", 0))
    end = int(1000 * manifest.get("finished", manifest.get("started", 0)))
    run = client.create_run(experiment_id, start_time=start, tags=tags,
                            run_name=f"{manifest['variant']}/seed={manifest['seed']}")
    params = [Param(key, value) for key, value in params_of(spec).items()]
    metrics = [Metric(key, value, end, 0) for key, value in numbers.items()]
    values = curves["value"].to_numpy(float)
    finite = np.isfinite(values)
    metrics += [Metric(key, value, start, step) for key, value, step in
                zip(curves["key"][finite], values[finite].tolist(), curves["step"][finite].tolist(), strict=True)]
    for first in range(0, len(params), PARAM_BATCH):
        client.log_batch(run.info.run_id, params=params[first:first + PARAM_BATCH])
    if not insert_metrics(client, run.info.run_id, metrics):
        for first in range(0, len(metrics), BATCH):
            client.log_batch(run.info.run_id, metrics=metrics[first:first + BATCH])
    # straight to the run's artifact location (client.log_artifacts would look the run up again)
    get_artifact_repository(run.info.artifact_uri).log_artifacts(str(folder))
    client.set_terminated(run.info.run_id, "FINISHED" if manifest["status"] == "done" else "FAILED", end_time=end)
    client.log_batch(run.info.run_id, tags=[RunTag(MIRRORED_TAG, version)])
