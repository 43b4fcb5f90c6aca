"""Faults injected for real: SIGKILL, SIGINT and SIGTERM mid-protocol, stored failures, concurrent
invocations, corrupt files, determinism."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from typer.testing import CliRunner

from ncactl import mirror
from ncactl.cli import app
from ncactl.protocol import expand, run_jobs
from ncactl.specs import deep_merge, load_experiments
from ncactl.store import CODE_VERSION, RENAMED_COLUMNS, Store, mirror_to_mlflow
from tests.test_protocol import CHILD_ENV, NCACTL, TINY_FILE, run_ncactl

SLOWER = deep_merge(TINY_FILE, {"defaults": {"ddqn": {"steps": 20}}})
"""Jobs of ~1-2 s (20 DDQN steps; 40 took twice as long for nothing these tests check): long enough
that a signal polled every 50 ms lands mid-protocol."""
JOBS = 8  # table2: four variants x two seeds


@pytest.fixture
def slow_file(tmp_path: Path) -> Path:
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(SLOWER))
    return path


def _start(*args: str) -> subprocess.Popen:
    """Start ``ncactl`` in its own session (so it can be killed as a group) without waiting."""
    return subprocess.Popen([*NCACTL, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=CHILD_ENV, start_new_session=True)


def _counts(stderr: str) -> tuple[int, int, int]:
    match = re.search(r"(\d+) done, \d+ reused, (\d+) already done, (\d+) held by another process, "
                      r"(\d+) failed", stderr)
    assert match, stderr
    done, skipped, busy, failed = map(int, match.groups())
    assert failed == 0
    return done, skipped, busy


def _frame_hash(path: Path) -> str:
    frame = pq.read_table(path).to_pandas()
    return hashlib.sha256(pd.util.hash_pandas_object(frame, index=False).values.tobytes()).hexdigest()


def test_sigkill_mid_protocol_then_resume_runs_only_the_missing_jobs(slow_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    args = ("train", "table2", "--experiments", str(slow_file), "--results", str(results), "--no-mlflow", "--quiet")
    process = _start(*args)
    store = Store(results)
    deadline = time.time() + 240
    while len(store.run_folders()) < 2 and time.time() < deadline and process.poll() is None:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    finished_before = {p: store.manifest(p)["finished"] for p in store.run_folders()}
    assert 2 <= len(finished_before) < JOBS, "the kill should land mid-protocol"
    for folder in store.run_folders():  # every folder that exists is whole
        for name in ("metrics.parquet", "evals.parquet"):
            pq.read_table(folder / name)
    resumed = run_ncactl(*args, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    done, skipped, _ = _counts(resumed.stderr)
    assert skipped == len(finished_before) and done == JOBS - len(finished_before)
    assert len(store.run_folders()) == JOBS
    for folder, finished in finished_before.items():  # finished runs untouched
        assert store.manifest(folder)["finished"] == finished
    assert not list(store.runs.rglob(".tmp-*")) and not list(store.runs.rglob(".trash-*"))
    for folder in store.run_folders():
        assert store.manifest(folder)["status"] == "done"
        for name in ("metrics.parquet", "evals.parquet"):
            pq.read_table(folder / name)


@pytest.mark.parametrize("signum, workers, whole_group", [(signal.SIGINT, 2, True), (signal.SIGTERM, 1, False)],
                         ids=["ctrl-c-with-2-workers", "sigterm-serial"])
def test_a_signal_mid_protocol_stores_no_failure_and_the_rerun_runs_exactly_the_missing_jobs(
        slow_file: Path, tmp_path: Path, signum: int, workers: int, whole_group: bool) -> None:
    """Issue 23, defect 1: a Ctrl-C stored bogus failures that no rerun retried. A terminal's Ctrl-C
    reaches the whole process group (workers too); a SIGTERM from a supervisor, the parent only."""
    results = tmp_path / "results"
    args = ("train", "table2", "--experiments", str(slow_file), "--results", str(results), "--no-mlflow",
            "--quiet", "--workers", str(workers))
    process = _start(*args)
    store = Store(results)
    deadline = time.time() + 240
    while not store.run_folders() and time.time() < deadline and process.poll() is None:
        time.sleep(0.05)
    at_signal = len(store.run_folders())
    (os.killpg if whole_group else os.kill)(process.pid, signum)
    sent = time.time()
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert time.time() - sent < 30, "the protocol must stop at once"
    assert "Traceback" not in stderr
    match = re.search(r"interrupted: (\d+) done, (\d+) not started", stderr)
    assert match, stderr
    stored = store.run_folders()
    assert 1 <= at_signal <= len(stored) <= at_signal + workers < JOBS + workers
    assert [store.manifest(f)["status"] for f in stored] == ["done"] * len(stored)  # no bogus failures
    assert (int(match[1]), int(match[2])) == (len(stored), JOBS - len(stored))
    leftovers = [*store.runs.rglob(".tmp-*"), *store.runs.rglob(".trash-*"), *store.cache.glob(".tmp-*")]
    assert not leftovers
    resumed = run_ncactl(*args, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    done, skipped, _ = _counts(resumed.stderr)  # and none failed
    assert (done, skipped) == (JOBS - len(stored), len(stored))
    assert [store.manifest(f)["status"] for f in store.run_folders()] == ["done"] * JOBS


def test_a_stored_failure_is_retried_unless_skip_failed(slow_file: Path, tmp_path: Path) -> None:
    """Issue 23, defect 1: ``is_done`` counted failed runs as done, so a bogus failure stayed forever."""
    results = tmp_path / "results"
    args = ("train", "table3", "--experiments", str(slow_file), "--results", str(results), "--seed", "0",
            "--no-mlflow", "--quiet")
    first = CliRunner().invoke(app, list(args))
    assert first.exit_code == 0, first.output
    store = Store(results)
    folder = store.run_dir("table3", "implicit", 0)
    manifest, evals = store.manifest(folder), _frame_hash(folder / "evals.parquet")
    bogus = {**manifest, "status": "failed", "reason": "AttributeError: partially initialized module"}
    (folder / "manifest.json").write_text(json.dumps(bogus))  # what a Ctrl-C used to leave
    skipped = CliRunner().invoke(app, [*args, "--skip-failed"])
    assert skipped.exit_code == 0 and "0 done" in skipped.output and "2 already done" in skipped.output
    assert store.manifest(folder)["status"] == "failed"
    retried = CliRunner().invoke(app, list(args))
    assert retried.exit_code == 0, retried.output
    assert "1 done" in retried.output and "1 already done" in retried.output
    assert store.manifest(folder)["status"] == "done" and store.manifest(folder)["finished"] > manifest["finished"]
    assert _frame_hash(folder / "evals.parquet") == evals  # the retry reproduces the run


def test_a_diverging_job_is_retried_and_says_it_failed_again(slow_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    args = ["train", "faulty", "--experiments", str(slow_file), "--results", str(results), "--scale", "smoke",
            "--no-mlflow", "--quiet"]
    assert CliRunner().invoke(app, args).exit_code == 1
    store = Store(results, "smoke")
    folder = store.run_dir("faulty", "diverging", 0)
    finished = store.manifest(folder)["finished"]
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 1 and "1 already done" in again.output and "1 failed" in again.output
    assert "failed again" in again.output
    assert store.manifest(folder)["status"] == "failed" and store.manifest(folder)["finished"] > finished
    kept = CliRunner().invoke(app, [*args, "--skip-failed"])
    assert kept.exit_code == 0 and "2 already done" in kept.output


def test_two_concurrent_invocations_run_each_job_once(slow_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    args = ("train", "table2", "--experiments", str(slow_file), "--results", str(results), "--quiet")
    first, second = _start(*args), _start(*args)
    outputs = [p.communicate(timeout=600) for p in (first, second)]
    assert first.returncode == 0 and second.returncode == 0, outputs
    done = [_counts(err)[0] for _, err in outputs]
    assert sum(done) == JOBS  # nobody ran a job twice, together they ran all
    store = Store(results)
    assert len(store.run_folders()) == JOBS
    assert all(store.manifest(p)["status"] == "done" for p in store.run_folders())
    mlflow.set_tracking_uri(f"sqlite:///{results / 'mlflow.db'}")
    runs = mlflow.search_runs(search_all_experiments=True)
    assert len(runs) == JOBS and runs["tags.run_id"].nunique() == JOBS


def test_same_seed_is_byte_identical_and_seeds_differ(slow_file: Path, tmp_path: Path) -> None:
    experiments = load_experiments(slow_file)
    jobs = expand(experiments, ["table3"], scale="full", variants=["implicit"])
    stores = [Store(tmp_path / name) for name in ("a", "b")]
    run_jobs(jobs, stores[0])
    run_jobs(jobs, stores[1], workers=2)
    for name in ("metrics.parquet", "evals.parquet"):
        hashes = [[_frame_hash(folder / name) for folder in store.run_folders()] for store in stores]
        assert hashes[0] == hashes[1]  # same spec + seed, 1 vs 2 workers: identical content
        assert hashes[0][0] != hashes[0][1]  # seeds 0 and 1 differ


def test_corrupt_parquet_is_named_and_the_report_goes_on(slow_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    store = Store(results, "smoke")
    run_jobs(expand(load_experiments(slow_file), ["table3"], scale="smoke"), store)
    broken = store.run_folders()[0] / "evals.parquet"
    broken.write_bytes(b"not parquet at all")
    result = CliRunner().invoke(app, ["report", "--experiments", str(slow_file), "--results", str(results),
                                      "--scale", "smoke", "--no-mlflow"])
    assert result.exit_code == 0, result.output
    assert "evals.parquet" in result.output and "skipped unreadable file" in result.output
    assert (results / "scales" / "smoke" / "report" / "REPORT.md").is_file()


def test_evaluate_on_a_corrupt_run_folder_exits_2_and_changes_nothing(slow_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(slow_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    folder = store.run_folders()[0]
    (folder / "model.pt").write_bytes(b"garbage")
    before = sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir())
    result = CliRunner().invoke(app, ["evaluate", str(folder), "--results", str(store.root)])
    assert result.exit_code == 2 and "corrupt" in result.output
    assert sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir()) == before
    (folder / "manifest.json").write_text("{ broken")
    result = CliRunner().invoke(app, ["evaluate", str(folder), "--results", str(store.root)])
    assert result.exit_code == 2 and "corrupt" in result.output


def test_an_interrupted_mlflow_sync_is_repaired_by_the_next(slow_file: Path, tmp_path: Path, monkeypatch) -> None:
    """Issue 23, defect 4: a stopped mirror left a run RUNNING with part of its metrics, forever."""
    from mlflow.tracking import MlflowClient

    results = tmp_path / "results"
    store = Store(results, "smoke")
    jobs = expand(load_experiments(slow_file), ["table3"], scale="smoke")
    run_jobs(jobs, store)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    real_insert = mirror.insert_metrics

    def stopped_mid_run(client, run_id, metrics):
        real_insert(client, run_id, metrics[:len(metrics) // 2])  # the metrics land half, then the sync dies
        raise ConnectionError("sync stopped mid-run")

    monkeypatch.setattr(mirror, "insert_metrics", stopped_mid_run)
    with pytest.warns(UserWarning, match="MLflow mirror not updated"):
        assert mirror_to_mlflow(store, uri) == 0
    monkeypatch.setattr(mirror, "insert_metrics", real_insert)
    client = MlflowClient(tracking_uri=uri)

    def active_runs():
        return client.search_runs([e.experiment_id for e in client.search_experiments()])

    broken = active_runs()
    assert [run.info.status for run in broken] == ["RUNNING"]  # the defect as it was seen
    expected = {}  # per stored run: how many td_loss points its metrics.parquet holds
    for folder in store.run_folders():
        metrics = pq.read_table(folder / "metrics.parquet").to_pandas()
        expected[store.manifest(folder)["run_id"]] = int((metrics["key"] == "train/td_loss").sum())
    assert len(client.get_metric_history(broken[0].info.run_id, "train/td_loss")) < expected[broken[0].data.tags["run_id"]]

    result = CliRunner().invoke(app, ["sync", "--results", str(results), "--mlflow-uri", uri])
    assert result.exit_code == 0 and "2 runs mirrored" in result.output, result.output
    repaired = active_runs()
    assert sorted(run.data.tags["run_id"] for run in repaired) == sorted(expected)  # one run per job
    assert {run.info.status for run in repaired} == {"FINISHED"}
    for run in repaired:
        assert len(client.get_metric_history(run.info.run_id, "train/td_loss")) == expected[run.data.tags["run_id"]]
    assert mirror_to_mlflow(store, uri) == 0  # level now

    run_jobs(jobs[:1], store, force=True)  # a rerun of a job (same run id) replaces its mirror too
    assert mirror_to_mlflow(store, uri) == 1
    assert len(active_runs()) == 2


def committed_evaluated_run() -> Path | None:
    """A committed run folder with stored robustness and reach rows (issue 23's was table3/implicit seed 3,
    replaced by the rerun at new defaults): any such folder shows whether earlier rows survive."""
    runs = Path(__file__).resolve().parent.parent / "results/runs"
    found = sorted(p.parent for p in runs.glob("experiment=*/variant=*/seed=*/robustness.parquet")
                   if (p.parent / "reach.parquet").is_file())
    return found[0] if found else None


COMMITTED_RUN = committed_evaluated_run()


def test_evaluate_and_reach_on_a_copy_of_a_committed_run_keep_every_earlier_row(tmp_path: Path) -> None:
    """Issue 23, defect 2: ``evaluate --weights best --episodes 3`` replaced the 20 committed episodes
    behind a README figure, and every ``reach`` call added a row."""
    if COMMITTED_RUN is None:
        pytest.skip("no committed run with robustness and reach rows in this checkout")
    folder = tmp_path / COMMITTED_RUN.name
    shutil.copytree(COMMITTED_RUN, folder)
    before = {name: pq.read_table(folder / name).to_pandas() for name in ("robustness.parquet", "reach.parquet")}
    runner = CliRunner()

    def invoke(*args: str) -> None:
        result = runner.invoke(app, [*args, str(folder), "--results", str(tmp_path / "results")])
        assert result.exit_code == 0, result.output

    def rows(name: str) -> pd.DataFrame:
        return pq.read_table(folder / name).to_pandas()

    def assert_earlier_rows_in_place(name: str) -> None:
        now = rows(name)
        old = before[name].rename(columns=RENAMED_COLUMNS)  # reach's seed is eval_seed now (issue 24)
        pd.testing.assert_frame_equal(now.iloc[:len(old)][list(old.columns)], old, check_dtype=False)

    evaluation = ("evaluate", "--weights", "best", "--episodes", "3", "--max-steps", "30")
    invoke(*evaluation)
    assert len(rows("robustness.parquet")) == len(before["robustness.parquet"]) + 3
    assert_earlier_rows_in_place("robustness.parquet")
    invoke(*evaluation)  # the same evaluation again: stored already, nothing added
    invoke("evaluate", "--weights", "best", "--episodes", "5", "--max-steps", "30")
    invoke("evaluate", "--weights", "best", "--episodes", "3", "--max-steps", "40")
    added = rows("robustness.parquet").iloc[len(before["robustness.parquet"]):]
    assert added.groupby(["episodes", "max_steps"]).size().to_dict() == {(3, 30): 3, (3, 40): 3, (5, 30): 5}
    assert set(added["code_version"]) == {CODE_VERSION}
    assert_earlier_rows_in_place("robustness.parquet")

    for _ in range(2):
        invoke("criticality", "reach", "--weights", "best", "--samples", "32")
    assert len(rows("reach.parquet")) == len(before["reach.parquet"]) + 1
    assert_earlier_rows_in_place("reach.parquet")
    assert rows("reach.parquet")["code_version"].iloc[-1] == CODE_VERSION


def test_ray_backend_gives_the_same_metrics_as_the_local_pool(slow_file: Path, tmp_path: Path) -> None:
    import ray  # the `ray` extra, installed by `make test`

    jobs = expand(load_experiments(slow_file), ["table3"], scale="smoke")
    local, remote = Store(tmp_path / "local"), Store(tmp_path / "ray")
    run_jobs(jobs, local)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        summary = run_jobs(jobs, remote, backend="ray")
    finally:
        ray.shutdown()
    assert summary.count("done") == len(jobs)
    for name in ("metrics.parquet", "evals.parquet"):
        assert [_frame_hash(f / name) for f in local.run_folders()] == \
               [_frame_hash(f / name) for f in remote.run_folders()]


def test_a_nan_lattice_is_replaced_and_counted_in_the_metrics(monkeypatch, make_spec) -> None:
    import torch

    from ncactl import ddqn
    from ncactl.nca import build_nca

    spec = make_spec()
    real, calls = ddqn.run_env_step, {"n": 0}

    def poisoned(params, x, obs, nca, generator, update_noise=0.0):
        x, q = real(params, x, obs, nca, generator, update_noise)
        calls["n"] += 1
        if x.shape[0] == 1 and calls["n"] in (5, 9):  # two acting lattices go bad mid-run
            x = x.clone()
            x[0, 0, 0, 0, 0] = float("nan") if calls["n"] == 5 else float("inf")
        return x, q

    monkeypatch.setattr(ddqn, "run_env_step", poisoned)
    records: dict[str, float] = {}
    state = build_nca(spec, 0).snapshot()
    result = ddqn.train_ddqn(spec, 0, state, log=lambda step, values: records.update(values))
    assert result.nonfinite_replaced == 2
    assert records["train/nonfinite_lattices"] == 2.0
    assert all(torch.isfinite(v).all() for v in result.state.values())


def test_clean_partial_removes_leftover_temporaries_but_not_those_another_process_is_writing(tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    store.ensure_writable()
    variant = store.runs / "experiment=table3" / "variant=standard"
    leftovers = [variant / ".tmp-seed=0-aaaa1111", variant / ".trash-seed=1-bbbb2222",
                 store.cache / ".tmp-0123abcd-cccc3333"]
    writing = [variant / ".tmp-seed=2-dddd4444", store.cache / ".tmp-4567ef01-eeee5555"]
    for folder in leftovers + writing:
        folder.mkdir(parents=True)
        (folder / "weights.pt").write_bytes(b"partial")
    held = [store.locks / "full.table3.standard.2.lock", store.locks / "pretrain.4567ef01.lock"]
    holder = subprocess.Popen(  # another process holds the locks of the two it is writing
        [sys.executable, "-c", "import sys, time, filelock\n"
         "locks = [filelock.FileLock(p) for p in sys.argv[1:]]\n"
         "[lock.acquire() for lock in locks]; print('held', flush=True); time.sleep(60)", *map(str, held)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert store.clean_partial() == len(leftovers)
    finally:
        holder.kill()
        holder.wait()
    assert not any(folder.exists() for folder in leftovers)
    assert all(folder.exists() for folder in writing)
    assert store.clean_partial() == len(writing)  # their writer is gone: now they are leftovers


def test_stored_results_and_markdown_do_not_make_the_code_dirty(tmp_path):
    import subprocess

    from ncactl.store import git_commit

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    for name in ("code.py", "README.md", "results/run.json"):
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text("0")
    git("add", ".")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "0")
    (tmp_path / "README.md").write_text("1")
    (tmp_path / "results/run.json").write_text("1")
    assert not git_commit.__wrapped__(tmp_path).endswith("-dirty")
    (tmp_path / "code.py").write_text("1")
    assert git_commit.__wrapped__(tmp_path).endswith("-dirty")


def test_a_ddqn_job_stopped_mid_training_resumes_from_its_checkpoint_with_the_same_result(
        slow_file: Path, tmp_path: Path) -> None:
    """A killed job's rerun went back to step 1; now it goes on from its last checkpoint (saved
    after every step here) and stores what an uninterrupted run stores."""
    results = tmp_path / "results"
    args = ("train", "table3", "--experiments", str(slow_file), "--variant", "implicit", "--seed", "0",
            "--no-mlflow", "--quiet")
    process = _start(*args, "--results", str(results), "--checkpoint-every", "0.001")
    checkpoints = results / "checkpoints"
    deadline = time.time() + 240
    while not list(checkpoints.glob("*.pt")) and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    store = Store(results)
    assert not store.run_folders() and len(list(checkpoints.glob("*.pt"))) == 1
    resumed = run_ncactl(*args, "--results", str(results), "--checkpoint-every", "0.001")
    assert resumed.returncode == 0, resumed.stderr
    (folder,) = store.run_folders()
    manifest = store.manifest(folder)
    (resume,) = manifest["summary"]["resumed_from"]
    assert 1 <= resume["step"] < 20 and manifest["wall_s"] > resume["wall_s"]
    assert not list(checkpoints.glob("*.pt"))  # removed once the run is stored
    plain = run_ncactl(*args, "--results", str(tmp_path / "plain"))
    assert plain.returncode == 0, plain.stderr
    (reference,) = Store(tmp_path / "plain").run_folders()
    for name in ("metrics.parquet", "evals.parquet", "lattice.parquet"):
        assert _frame_hash(folder / name) == _frame_hash(reference / name), name
    assert (folder / "model.pt").read_bytes() == (reference / "model.pt").read_bytes()
    assert "resumed_from" not in Store(tmp_path / "plain").manifest(reference)["summary"]
