"""The result store: run folders, Parquet, manifests, locks, the pre-training cache, MLflow mirror.

The only module that touches ``results/`` (docs/design.md, result store). Layout::

    <root>/runs/experiment=<e>/variant=<v>/seed=<k>/          scale "full" (the paper's counts)
        spec.json  manifest.json  metrics.parquet  evals.parquet  model.pt  [extra parquet]
    <root>/scales/<scale>/runs/experiment=<e>/...             any other named scale
    <root>/cache/pretrain/<hash>/   weights.pt  metrics.parquet  info.json
    <root>/locks/                   one lock file per job (filelock)
    <root>/checkpoints/             a DDQN job's state while it trains (ncactl.checkpoint), not committed
    <root>/mlflow.db                the MLflow mirror (rebuilt from the Parquet store, ncactl.mirror)
    <root>/mlartifacts/             its artifacts (copies of the run folders' files)
    <root>/mlflow.log               MLflow's own log lines

A run folder is written under a dot-prefixed temporary name (ignored by pyarrow.dataset) and
renamed when complete, so a folder that exists is whole.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import io
import json
import os
import platform
import shutil
import subprocess
import sys
import time
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import filelock
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from ncactl.specs import GATE_FIELDS, READOUT_FIELDS, RunSpec, spec_hash

CODE_VERSION = "0.4.0"
"""Bumped whenever a change alters results; part of every run id (not the git commit, so
unrelated commits do not invalidate finished runs; the commit is recorded in the manifest).
0.3.0: every evaluation episode draws its lattice, fire masks and conditions from its own
seed's stream (validation curves, ES fitness and evaluations changed). 0.4.0: DDQN's default
lattice regime is the method's ``acting`` (``pool`` wrote the learning lattices back too), and the
stored final lattice draws from its own stream. ``tests/test_golden.py``
fails when the numbers of a tiny run change while this stays the same."""

PRETRAIN_CODE_VERSION = "0.2.0"
"""Part of every pre-training cache key; bumped whenever a change alters pre-trained weights. Kept
apart from CODE_VERSION so a change to control training or evaluation (0.3.0) leaves the
committed pre-training cache valid (pre-training is bit for bit what it was at 0.2.0)."""

METRICS_SCHEMA = pa.schema([("stage", pa.string()), ("step", pa.int64()), ("key", pa.string()),
                            ("value", pa.float64())])
EVALS_SCHEMA = pa.schema([("stage", pa.string()), ("step", pa.int64()), ("episode", pa.int64()),
                          ("env_seed", pa.int64()), ("score", pa.float64()), ("length", pa.int64())])


class StoreError(RuntimeError):
    """The results directory cannot be used (unwritable, corrupt run folder, ...)."""


@functools.cache
def git_commit(here: Path = Path(__file__).resolve().parent) -> str:
    """The commit of the code that runs, with ``-dirty`` when the tree has local changes.

    Changes to stored results and to Markdown pages do not make the code dirty: a protocol run
    commits run folders into the same tree, and the next run's code is still the commit's.
    """
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                                text=True, check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                                ":(exclude,top)results", ":(exclude,glob,top)**/*.md"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


@functools.cache
def package_versions() -> dict[str, str]:
    names = ["torch", "gymnasium", "numpy", "pandas", "pyarrow", "pydantic", "mlflow"]
    versions = {"python": platform.python_version()}
    for name in names:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "missing"
    return versions


GATE_VERSION = "1"
"""Part of the run id and training key of success-gated runs only (``spec.pretrain.gated``): a gated
run differs from the ungated one its spec described before gating existed (it may start from another
attempt, or fail), so it gets a new id; ungated runs keep theirs."""


def _with_gate(payload: dict, spec: RunSpec) -> dict:
    if spec.pretrain.gated:
        payload["gate"] = GATE_VERSION
    return payload


def run_id(spec: RunSpec, seed: int) -> str:
    """Content hash of the resolved spec, the seed and the code version (and the gate, when gated)."""
    return spec_hash(_with_gate({"spec": spec.hash_payload(), "seed": seed, "code": CODE_VERSION}, spec))


def training_key(spec: RunSpec, seed: int) -> str:
    """Content hash of what determines a run's numbers: the spec without its experiment / variant
    names and protocol seed count, the seed and the code version. Table I "new", Table II "new"
    and Table III "standard" are one training (the seed streams never see the names)."""
    payload = spec.hash_payload(exclude={"experiment", "variant", "seeds"})
    return spec_hash(_with_gate({"spec": payload, "seed": seed, "code": CODE_VERSION}, spec))


def pretrain_key(spec: RunSpec, seed: int) -> str:
    """Content hash of everything that determines pre-trained weights (not the Q readout, nor the
    success test and gating). ``seed``: the run seed, or an attempt's sub-seed (``attempt_seed``)."""
    return spec_hash({"env": spec.env.id, "nca": spec.nca.hash_payload(exclude=set(READOUT_FIELDS)),
                      "pretrain": spec.pretrain.hash_payload(exclude=set(GATE_FIELDS)), "seed": seed,
                      "code": PRETRAIN_CODE_VERSION})


PARTITION_KEYS = ("experiment", "variant", "seed")
"""The Hive partitions of a run tree: no table in a run folder has a column of these names."""

RENAMED_COLUMNS = {"seed": "eval_seed"}
"""Columns of stored run-folder tables from before a name clashed with a partition (reach.parquet's
sampling seed): renamed whenever the file is read through the store or extended."""


def store_schema(table: pa.Table) -> pa.Table:
    """``table`` as the store writes it: text as ``string`` (pandas 3 makes ``large_string``; mixed,
    the two types break a dataset over several files), no column named like a partition."""
    fields = []
    for field_ in table.schema:
        name = RENAMED_COLUMNS.get(field_.name, field_.name)
        kind = pa.string() if pa.types.is_large_string(field_.type) else field_.type
        fields.append(pa.field(name, kind, field_.nullable))
    return table.rename_columns([f.name for f in fields]).cast(pa.schema(fields)).replace_schema_metadata(None)


def write_parquet(frame: pd.DataFrame | pa.Table, path: Path, schema: pa.Schema | None = None) -> None:
    """Write a frame (or an Arrow table) to ``path`` through a temporary file and a rename (never
    half-written), in the store's schema (:func:`store_schema`)."""
    table = frame if isinstance(frame, pa.Table) else pa.Table.from_pandas(frame, schema=schema, preserve_index=False)
    table = store_schema(table)
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write`` a file at a unique dot-named temporary sibling, then rename it to ``path`` (never
    half-written); a write or rename that fails removes the temporary and raises."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """An exclusive lock on a folder itself (``flock`` on its descriptor: no lock file is left in a
    committed run folder), held while its Parquet files are read and extended."""
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX)
        yield
    finally:
        os.close(descriptor)  # closing releases the lock


def _matching(stored: pd.DataFrame, key: dict[str, Any]) -> pd.Series:
    """bool over ``stored``'s rows: those whose key columns equal ``key`` (a missing column or a
    null never matches)."""
    same = pd.Series(True, index=stored.index)
    for column, value in key.items():
        same &= (stored[column] == value) if column in stored else False
    return same


def read_table(path: Path) -> pd.DataFrame:
    """A stored Parquet file in the store's schema (:func:`store_schema`); StoreError if unreadable."""
    try:
        return store_schema(pq.read_table(path)).to_pandas()
    except (OSError, pa.ArrowException) as error:
        raise StoreError(f"{path} is unreadable: {error}") from None


def find_rows(path: Path, key: dict[str, Any]) -> pd.DataFrame | None:
    """The rows of the Parquet file at ``path`` whose key columns equal ``key``, or None."""
    if not path.is_file():
        return None
    stored = read_table(path)
    same = _matching(stored, key)
    return stored[same].reset_index(drop=True) if same.any() else None


def append_rows(path: Path, rows: pd.DataFrame, keys: list[str]) -> tuple[pd.DataFrame, bool]:
    """Add one keyed group of rows to the Parquet file at ``path``; stored rows are never replaced.

    ``rows`` hold one value per key column (everything that defines the evaluation they come from).
    When the file already holds rows with the same keys, nothing is written (the same evaluation is
    not stored twice) and those rows are returned. Stored rows from before a key column existed
    have nulls there, so they never match a new key. New columns are added to the file with nulls
    in the older rows, whose values and types stay as they were.

    Returns:
        (the stored rows of this key, True when they were added now).
    """
    key = {column: rows[column].iloc[0] for column in keys}
    with folder_lock(path.parent):
        stored = find_rows(path, key)
        if stored is not None:
            return stored, False
        table = store_schema(pa.Table.from_pandas(rows, preserve_index=False))
        if path.is_file():
            table = pa.concat_tables([store_schema(pq.read_table(path)), table], promote_options="permissive")
        write_parquet(table, path)
    return rows, True


def ensure_writable_file(path: Path) -> None:
    """Create the folder of ``path`` and check that a file can be written there; StoreError if not
    (called before any work is done for it)."""
    path = Path(path)
    if path.is_dir():
        raise StoreError(f"{path} is a folder, not a file name")
    ensure_writable_folder(path.parent, f"cannot write {path}")


def ensure_writable_folder(folder: Path, what: str | None = None) -> None:
    """Create ``folder`` and write and remove a dot-named probe file in it; StoreError if it cannot."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".probe-{uuid.uuid4().hex}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise StoreError(f"{what or f'{folder} is not writable'}: {error.strerror or error}") from None


def temporary_sibling(final: Path, kind: str = "tmp") -> Path:
    """A unique dot-prefixed sibling ``.<kind>-<final name>-<hex>`` of ``final`` to write it under
    (or, with kind "trash", to move an old copy aside); dot names are ignored by pyarrow.dataset."""
    return final.parent / f".{kind}-{final.name}-{uuid.uuid4().hex[:8]}"


def move_aside(folder: Path) -> Path:
    """Rename ``folder`` to a trash sibling (atomic) and return it, to be removed at leisure: a crash
    in between leaves a leftover that :meth:`Store.clean_partial` removes, never half a folder."""
    trash = temporary_sibling(folder, "trash")
    os.replace(folder, trash)
    return trash


def final_of(temporary: Path) -> Path:
    """The folder a :func:`temporary_sibling` stands for."""
    return temporary.with_name(temporary.name.split("-", 1)[1].rsplit("-", 1)[0])


def folder_parts(folder: Path) -> tuple[str, str, str]:
    """(experiment, variant, seed) of a run folder ``.../experiment=E/variant=V/seed=S``, from its path."""
    return (folder.parent.parent.name.removeprefix("experiment="), folder.parent.name.removeprefix("variant="),
            folder.name.removeprefix("seed="))


def write_json(data: Any, path: Path) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n"))


@dataclass
class RunRecorder:
    """Collects a run's records in memory (off the hot path); the store writes them once."""

    metrics: list[tuple[str, int, str, float]] = field(default_factory=list)
    evals: list[tuple[str, int, int, int, float, int]] = field(default_factory=list)
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)

    def logger(self, stage: str):
        """A ``log(step, values)`` callback that files records under ``stage``."""
        def log(step: int, values: dict[str, float]) -> None:
            for key, value in values.items():
                self.metrics.append((stage, int(step), key, float(value)))
        return log

    def add_eval(self, stage: str, step: int, episode: int, env_seed: int, score: float, length: int) -> None:
        self.evals.append((stage, int(step), int(episode), int(env_seed), float(score), int(length)))

    def metrics_frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.metrics, columns=METRICS_SCHEMA.names)

    def evals_frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.evals, columns=EVALS_SCHEMA.names)


FULL_SCALE = "full"


def scale_suffix(scale: str) -> str:
    """"" at scale full, "@<scale>" otherwise: how job names and MLflow experiments show a scale."""
    return "" if scale == FULL_SCALE else f"@{scale}"


class CheckpointFile:
    """The bytes of one job's checkpoint (:mod:`ncactl.checkpoint` serialises them): written whole or
    not at all (a temporary, then a rename), read, removed."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def read(self) -> bytes | None:
        """The file's bytes, or None when there is none."""
        try:
            return self.path.read_bytes()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def write(self, data: bytes) -> None:
        """Replace the file by ``data`` atomically (:func:`atomic_write`); OSError when it cannot be written."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(self.path, lambda tmp: tmp.write_bytes(data))

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


class Store:
    """A results directory, seen at one scale: each scale has its own run tree, so a run at one
    scale never replaces a run at another; the pre-training cache (content-hashed) is shared."""

    def __init__(self, root: str | Path, scale: str = FULL_SCALE):
        self.root = Path(root)
        self.scale = scale
        self.runs = self.root / "runs" if scale == FULL_SCALE else self.root / "scales" / scale / "runs"
        self.cache = self.root / "cache" / "pretrain"
        self.locks = self.root / "locks"

    def scales(self) -> list["Store"]:
        """This results directory at every scale that holds runs (full first)."""
        others = sorted(p.name for p in (self.root / "scales").glob("*") if (p / "runs").is_dir())
        return [Store(self.root, name) for name in [FULL_SCALE, *others]]

    def ensure_writable(self) -> None:
        """Create the store's folders; StoreError when the directory cannot be written."""
        for folder in (self.runs, self.cache, self.locks):
            ensure_writable_folder(folder, f"results directory {self.root} is not writable")

    # ------------------------------------------------------------------ run folders

    def run_dir(self, experiment: str, variant: str, seed: int) -> Path:
        return self.runs / f"experiment={experiment}" / f"variant={variant}" / f"seed={seed}"

    def checkpoint_file(self, spec: RunSpec, seed: int, device: str) -> "CheckpointFile":
        """A job's DDQN checkpoint while it trains (``<root>/checkpoints/``, not committed): one file
        per scale, job and device, whichever run id it holds (:mod:`ncactl.checkpoint`)."""
        name = f"{self.scale}.{spec.experiment}.{spec.variant}.{seed}.{device}.pt"
        return CheckpointFile(self.root / "checkpoints" / name)

    def manifest(self, folder: Path) -> dict | None:
        """The manifest of a run folder, or None when it is missing or unreadable."""
        try:
            return json.loads((folder / "manifest.json").read_text())
        except (OSError, ValueError):
            return None

    def stored_manifest(self, spec: RunSpec, seed: int) -> dict | None:
        """The manifest of this exact job (same run id) when it was stored earlier, else None."""
        manifest = self.manifest(self.run_dir(spec.experiment, spec.variant, seed))
        return manifest if manifest and manifest.get("run_id") == run_id(spec, seed) else None

    def stored_status(self, spec: RunSpec, seed: int) -> str | None:
        """"done" or "failed" when this exact job (same run id) was stored earlier, else None."""
        status = (self.stored_manifest(spec, seed) or {}).get("status")
        return status if status in ("done", "failed") else None

    def is_done(self, spec: RunSpec, seed: int, *, count_failed: bool = False) -> bool:
        """True when this exact job (same run id) finished earlier as done; a failed run counts
        only with ``count_failed`` (``--skip-failed``): by default a rerun retries it."""
        status = self.stored_status(spec, seed)
        return status == "done" or (count_failed and status == "failed")

    def job_lock(self, spec: RunSpec, seed: int) -> filelock.FileLock:
        """A lock that keeps two processes from running the same job."""
        return self._job_lock(spec.experiment, spec.variant, seed)

    def _job_lock(self, experiment: str, variant: str, seed: int | str) -> filelock.FileLock:
        return filelock.FileLock(self.locks / f"{self.scale}.{experiment}.{variant}.{seed}.lock")

    def commit_run(self, spec: RunSpec, seed: int, recorder: RunRecorder, *, status: str,
                   reason: str = "", started: float, model: bytes | None = None,
                   summary: dict | None = None, command: list[str] | None = None,
                   machine: dict | None = None, earlier_s: float = 0.0) -> Path:
        """Write a complete run folder atomically and return its path.

        ``earlier_s``: seconds a resumed job trained in earlier sessions, up to its checkpoint
        (``wall_s`` counts them; ``started`` is this session's start).
        ``machine``: where the numbers were computed (``ncactl.machine.machine_info``: CPU model,
        instruction sets, torch's CPU capability, threads, forced kernels).
        """
        final = self.run_dir(spec.experiment, spec.variant, seed)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_sibling(final)
        tmp.mkdir()
        write_json(spec.model_dump(mode="json"), tmp / "spec.json")
        write_parquet(recorder.metrics_frame(), tmp / "metrics.parquet", METRICS_SCHEMA)
        write_parquet(recorder.evals_frame(), tmp / "evals.parquet", EVALS_SCHEMA)
        for name, frame in recorder.tables.items():
            write_parquet(frame, tmp / f"{name}.parquet")
        if model is not None:
            (tmp / "model.pt").write_bytes(model)
        manifest = {
            "run_id": run_id(spec, seed), "experiment": spec.experiment, "variant": spec.variant,
            "seed": seed, "scale": self.scale, "training_key": training_key(spec, seed),
            "git_commit": git_commit(), "code_version": CODE_VERSION,
            "versions": dict(package_versions()), "machine": machine or {},
            "command": command if command is not None else sys.argv,
            "started": started, "finished": time.time(), "wall_s": time.time() - started + earlier_s,
            "status": status, "reason": reason, "summary": summary or {},
        }
        write_json(manifest, tmp / "manifest.json")
        self._replace(final, tmp)
        return final

    def find_training(self, spec: RunSpec, seed: int) -> Path | None:
        """A finished (done) run folder of this scale with the same training, or None: the one that
        trained it, else a copy of it (whose source was since rerun or removed; it holds the same files)."""
        key = training_key(spec, seed)
        copies = []
        for folder in self.run_folders():
            manifest = self.manifest(folder)
            if manifest and manifest.get("training_key") == key and manifest.get("status") == "done":
                if not manifest.get("reused_from"):
                    return folder
                copies.append(folder)
        return copies[0] if copies else None

    def reuse_run(self, spec: RunSpec, seed: int, source: Path, started: float) -> Path:
        """Commit this job's run folder as a copy of ``source`` (the same training, stored under
        another experiment / variant): its data files, its own spec, a manifest naming the source.
        When ``source`` is the job's own folder (only a name or the seed count changed), relabel it
        in place: new spec and run id, the rest of its manifest as it was."""
        final = self.run_dir(spec.experiment, spec.variant, seed)
        if source.resolve() == final.resolve():  # its own training, under a new run id (a name or the seed count changed)
            manifest = dict(self.manifest(final) or {})
            manifest.update(run_id=run_id(spec, seed), relabelled=time.time(), command=sys.argv,
                            relabelled_by_commit=git_commit())
            write_json(spec.model_dump(mode="json"), final / "spec.json")
            write_json(manifest, final / "manifest.json")  # last: the run id is what marks the job done
            return final
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = temporary_sibling(final)
        shutil.copytree(source, tmp, ignore=shutil.ignore_patterns("spec.json", "manifest.json", ".*"))
        write_json(spec.model_dump(mode="json"), tmp / "spec.json")
        manifest = dict(self.manifest(source) or {})
        trained = {"source_started": manifest.get("started"), "source_finished": manifest.get("finished")}
        if manifest.get("reused_from"):  # a copy of a copy: the times stay the training's
            trained = {name: manifest.get(name) for name in trained}
        manifest.update(run_id=run_id(spec, seed), experiment=spec.experiment, variant=spec.variant,
                        reused_from=str(source.relative_to(self.runs)), **trained, started=started, finished=time.time(),
                        command=sys.argv, reused_by_commit=git_commit())  # wall_s stays the training's
        write_json(manifest, tmp / "manifest.json")
        self._replace(final, tmp)
        return final

    def _replace(self, final: Path, tmp: Path) -> None:
        """Move a complete temporary folder into place, replacing an older folder atomically."""
        if final.exists():
            trash = move_aside(final)
            os.replace(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)

    def run_folders(self) -> list[Path]:
        """Every committed run folder (those with a manifest), sorted."""
        return sorted(p.parent for p in self.runs.glob("experiment=*/variant=*/seed=*/manifest.json"))

    def clean_partial(self) -> int:
        """Remove temporary folders left by killed processes (run folders of this scale and
        pre-training cache entries); return how many were removed. A temporary whose job lock
        another process holds is being written now and is left alone."""
        leftovers = [*self.runs.glob("experiment=*/variant=*/.tmp-*"),
                     *self.runs.glob("experiment=*/variant=*/.trash-*"), *self.cache.glob(".tmp-*")]
        removed = 0
        for folder in leftovers:
            with self._unless_written(final_of(folder)) as free:
                if free:
                    shutil.rmtree(folder, ignore_errors=True)
                    removed += 1
        return removed

    def remove_run(self, folder: Path, run: str) -> str:
        """Remove a committed run folder if it still holds run id ``run``: "removed"; "busy" when a
        job is writing it now; "changed" when it holds another run (or is gone) by the time the
        job lock is held. The folder is moved aside first, so a crash leaves a leftover that
        :meth:`clean_partial` removes, never half a folder."""
        with self._unless_written(folder) as free:
            if not free:
                return "busy"
            if (self.manifest(folder) or {}).get("run_id") != run:
                return "changed"
            shutil.rmtree(move_aside(folder), ignore_errors=True)
            return "removed"

    @contextlib.contextmanager
    def _unless_written(self, final: Path) -> Iterator[bool]:
        """Hold the writer lock of ``final`` if no writer holds it now: yields True while held, else
        False at once (a writer is busy there; nothing waits)."""
        lock = self._writer_lock(final)
        try:
            lock.acquire(timeout=0)
        except filelock.Timeout:
            held = False
        else:
            held = True
        if not held:
            yield False
            return
        try:
            yield True
        finally:
            lock.release()

    def _writer_lock(self, final: Path) -> filelock.FileLock:
        """The lock that a writer of ``final`` (a run folder or a cache entry) holds while writing it."""
        if final.parent == self.cache:
            return self.pretrain_lock(final.name)
        return self._job_lock(*folder_parts(final))

    def find_run(self, run: str | Path) -> Path:
        """A run folder from a path, or from a run id looked up in every scale of this directory.

        Raises:
            StoreError: neither a folder nor a stored run id.
        """
        folder = Path(run)
        if folder.is_dir():
            return folder
        for scaled in self.scales():
            for candidate in scaled.run_folders():
                manifest = scaled.manifest(candidate)
                if manifest and manifest.get("run_id") == str(run):
                    return candidate
        raise StoreError(f"no run folder or run id {str(run)!r} (looked in every scale under {self.root})")

    def run_rows(self, folder: Path, name: str, key: dict[str, Any]) -> pd.DataFrame | None:
        """The rows of a run folder's ``<name>.parquet`` whose key columns equal ``key``, or None."""
        return find_rows(Path(folder) / f"{name}.parquet", key)

    def add_run_rows(self, folder: Path, name: str, rows: pd.DataFrame, keys: list[str]) -> tuple[pd.DataFrame, bool]:
        """Add one keyed group of rows to a run folder's ``<name>.parquet`` (:func:`append_rows`:
        stored rows are never replaced). Returns (the stored rows of this key, True when added now)."""
        return append_rows(Path(folder) / f"{name}.parquet", rows, keys)

    # ------------------------------------------------------------------ beside the run tree

    def report_folder(self) -> Path:
        """Where this scale's report goes: ``<root>/report`` at scale full,
        ``<root>/scales/<scale>/report`` at any other (the Makefile follows the same rule)."""
        return self.runs.parent / "report"

    def findings(self) -> str | None:
        """The hand-written reading of this scale's tables (``FINDINGS.md`` beside its run tree,
        committed), or None."""
        path = self.runs.parent / "FINDINGS.md"
        return path.read_text().strip() if path.is_file() else None

    @property
    def first_reproduction_file(self) -> Path:
        """``<root>/first-reproduction/claims.csv``: the first reproduction's claim verdicts, frozen from
        git history (:mod:`ncactl.commands.first_reproduction`; one per results directory, scale full)."""
        return self.root / "first-reproduction" / "claims.csv"

    def first_reproduction_claims(self) -> pd.DataFrame | None:
        """The frozen first-reproduction claims table, or None when the results directory has none."""
        path = self.first_reproduction_file
        return pd.read_csv(path, dtype=str).astype({"runs": int}) if path.is_file() else None

    def write_first_reproduction_claims(self, table: pd.DataFrame) -> Path:
        path = self.first_reproduction_file
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda tmp: table.to_csv(tmp, index=False, lineterminator="\n"))
        return path

    @property
    def ising_folder(self) -> Path:
        """``<root>/ising``: the Ising scan behind Figs. 1-2 (one per results directory, no scale)."""
        return self.root / "ising"

    def ising_figures_folder(self) -> Path:
        """Where ``ncactl criticality ising`` renders Figs. 1-2: the full-scale report's figures."""
        return self.root / "report" / "figures"

    def write_ising(self, scan: pd.DataFrame, profiles: pd.DataFrame) -> Path:
        """Store an Ising study (``scan.parquet``: xi per replica; ``profiles.parquet``: C(r));
        return its folder."""
        self.ising_folder.mkdir(parents=True, exist_ok=True)
        write_parquet(scan, self.ising_folder / "scan.parquet")
        write_parquet(profiles, self.ising_folder / "profiles.parquet")
        return self.ising_folder

    def mlflow_log(self) -> Path:
        """``<root>/mlflow.log``, MLflow's own log lines (its folder created)."""
        self.root.mkdir(parents=True, exist_ok=True)
        return self.root / "mlflow.log"

    # ------------------------------------------------------------------ pre-training cache

    def cached_pretrain(self, key: str) -> Path | None:
        folder = self.cache / key
        return folder if (folder / "info.json").is_file() else None

    def pretrain_lock(self, key: str) -> filelock.FileLock:
        return filelock.FileLock(self.locks / f"pretrain.{key}.lock")

    def pretrain_info(self, cached: Path) -> dict:
        """The ``info.json`` of a cache entry (success measures, final xi, key, seed)."""
        return json.loads((Path(cached) / "info.json").read_text())

    def pretrain_weights(self, cached: Path) -> io.BytesIO:
        """The serialised weights of a cache entry (``torch.load`` them; the store never imports torch)."""
        return io.BytesIO((Path(cached) / "weights.pt").read_bytes())

    def pretrain_metrics(self, cached: Path) -> pd.DataFrame:
        """The pre-training curves of a cache entry (the metrics schema)."""
        return read_table(Path(cached) / "metrics.parquet")

    def commit_pretrain(self, key: str, weights: bytes, metrics: pd.DataFrame, info: dict) -> Path:
        final = self.cache / key
        tmp = temporary_sibling(final)
        tmp.mkdir(parents=True)
        (tmp / "weights.pt").write_bytes(weights)
        write_parquet(metrics, tmp / "metrics.parquet", METRICS_SCHEMA)
        write_json(info, tmp / "info.json")
        if final.exists():
            shutil.rmtree(tmp)
        else:
            os.replace(tmp, final)
        return final


# ---------------------------------------------------------------------- reading

def read_run(folder: Path) -> dict[str, Any]:
    """Read one run folder: manifest, spec, metrics and evals frames.

    Raises:
        StoreError: the folder is missing, or a file in it is corrupt.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise StoreError(f"run folder not found: {folder}")
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        spec = json.loads((folder / "spec.json").read_text())
    except (OSError, ValueError) as error:
        raise StoreError(f"run folder {folder} is corrupt or incomplete: {error}") from None
    frames = {}
    for name in ("metrics", "evals"):
        try:
            frames[name] = pq.read_table(folder / f"{name}.parquet").to_pandas()
        except (OSError, pa.ArrowException) as error:
            raise StoreError(f"{folder / (name + '.parquet')} is unreadable: {error}") from None
    return {"manifest": manifest, "spec": spec, **frames}


def runs_dataset(store: Store, name: str | None = None):
    """This scale's run tree as one ``pyarrow.dataset`` (Hive partitions experiment/variant/seed).

    ``name`` restricts it to one table (``"metrics"``, ``"evals"``, ...); without it every Parquet
    file is read under the union of their schemas (columns a file lacks are null). Non-Parquet
    files of the run folders (spec, manifest, weights) are skipped.
    """
    pattern = f"experiment=*/variant=*/seed=*/{name or '*'}.parquet"
    files = sorted(str(p) for p in store.runs.glob(pattern))
    keys = pa.schema([("experiment", pa.string()), ("variant", pa.string()), ("seed", pa.int64())])
    schema = pa.unify_schemas([pq.read_schema(f).remove_metadata() for f in files] + [keys]) if files else None
    partitioning = ds.partitioning(keys, flavor="hive")
    return ds.dataset(files, schema=schema, format="parquet", partitioning=partitioning,
                      partition_base_dir=str(store.runs))


def read_spec(folder: Path) -> dict:
    """The resolved spec (``spec.json``) of a run folder, as stored."""
    return json.loads((Path(folder) / "spec.json").read_text())


def run_table(folder: Path, name: str) -> pd.DataFrame | None:
    """Table ``<name>.parquet`` of a run folder (``"metrics"``, ``"lattice"``, ``"robustness"``, ...)
    in the store's schema, or None when the run has none; StoreError when it is unreadable."""
    path = Path(folder) / f"{name}.parquet"
    return read_table(path) if path.is_file() else None


def load_model_bytes(folder: Path) -> io.BytesIO:
    """A run folder's ``model.pt`` (spec, final and best state), to ``torch.load``."""
    path = Path(folder) / "model.pt"
    if not path.is_file():
        raise StoreError(f"{folder} holds no model.pt")
    return io.BytesIO(path.read_bytes())


def collect(store: Store, name: str) -> tuple[pd.DataFrame, list[str]]:
    """Concatenate ``<name>.parquet`` of every run folder with its experiment/variant/seed.

    Returns:
        (frame, problems): unreadable files are skipped and named in ``problems``.
    """
    frames, problems = [], []
    for folder in store.run_folders():
        path = folder / f"{name}.parquet"
        if not path.is_file():
            continue
        try:
            frame = store_schema(pq.read_table(path)).to_pandas()
        except (OSError, pa.ArrowException) as error:
            problems.append(f"{path}: {error}")
            continue
        manifest = store.manifest(folder) or {}
        frame.insert(0, "seed", manifest.get("seed"))
        frame.insert(0, "variant", manifest.get("variant"))
        frame.insert(0, "experiment", manifest.get("experiment"))
        frames.append(frame)
    return (pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()), problems


def summaries(store: Store) -> tuple[pd.DataFrame, list[str]]:
    """One row per run from the manifests' ``summary`` blocks (see ``evaluate.run_summary``)."""
    rows, problems = [], []
    for folder in store.run_folders():
        manifest = store.manifest(folder)
        if manifest is None:
            problems.append(f"{folder / 'manifest.json'}: unreadable")
            continue
        rows.append(summary_row(manifest))
    return pd.DataFrame(rows), problems


def summary_row(manifest: dict) -> dict[str, Any]:
    """A run's row of :func:`summaries`: who it is, its status and cost, and its manifest's ``summary`` block."""
    return {"experiment": manifest["experiment"], "variant": manifest["variant"],
            "seed": manifest["seed"], "status": manifest["status"],
            "reason": manifest.get("reason", ""), "wall_s": manifest.get("wall_s"),
            "git_commit": manifest.get("git_commit"), "run_id": manifest.get("run_id"),
            "training_key": manifest.get("training_key"),
            "reused": bool(manifest.get("reused_from")), **manifest.get("summary", {})}


# ---------------------------------------------------------------------- MLflow mirror

def mirror_to_mlflow(store: Store, uri: str | None = None, progress=None, only_scale: bool = False) -> int:
    """Bring the MLflow mirror level with the Parquet store (``ncactl.mirror``); return the number
    of runs written (added, or repaired). ``progress(done, total)`` is called per run folder.
    Every scale's runs are mirrored, or with ``only_scale`` only those of ``store.scale``.

    One process does this (never the workers): SQLite stores race under concurrent migration.
    When the tracking store is unavailable or locked, warn and return; a later call catches up.
    MLflow's own log lines go to ``<results>/mlflow.log``.
    """
    from ncactl import mirror

    uri = mirror.tracking_uri(store, uri)
    try:
        store.locks.mkdir(parents=True, exist_ok=True)
        mirror.quiet_third_party(store.mlflow_log())
        with filelock.FileLock(store.locks / "mlflow.lock", timeout=600):
            return mirror.mirror(store, uri, progress, only_scale=only_scale)
    except Exception as error:  # the mirror must never cost a stored run
        warnings.warn(f"MLflow mirror not updated ({type(error).__name__}: {error}); "
                      f"the Parquet store is complete, rerun `ncactl sync` later", stacklevel=2)
        return 0
