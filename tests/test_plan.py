"""``--dry-run``: each job's action as run_jobs would take it, estimates from stored runs, and nothing written."""

from __future__ import annotations

from pathlib import Path

import yaml
from typer.testing import CliRunner

from ncactl.checkpoint import Checkpoint
from ncactl.cli import app
from ncactl.commands.plan import estimates, plan, summary_rows
from ncactl.protocol import expand, job_checkpoint, run_jobs
from ncactl.specs import load_experiments
from ncactl.store import Store
from tests.test_protocol import TINY_FILE


def tiny(tmp_path: Path) -> Path:
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    return path


def test_the_plan_says_done_run_and_reuse_and_estimates_from_the_stored_run(tmp_path: Path) -> None:
    experiments = load_experiments(tiny(tmp_path))
    store = Store(tmp_path / "results")
    run_jobs(expand(experiments, ["table3"], scale="full", seed=0, variants=["standard"]), store)
    stored = store.manifest(store.run_dir("table3", "standard", 0))["wall_s"]
    # table2 "new" is table3 "implicit" (the same training), which this call runs: copied, never run
    jobs = expand(experiments, ["table3"], scale="full") + expand(experiments, ["table2"], scale="full", variants=["new"])
    planned = plan(jobs, store)
    actions = {(p.job.spec.experiment, p.job.spec.variant, p.job.seed): p.action for p in planned}
    assert actions == {("table3", "standard", 0): "done", ("table3", "standard", 1): "run",
                       ("table3", "implicit", 0): "run", ("table3", "implicit", 1): "run",
                       ("table2", "new", 0): "reuse", ("table2", "new", 1): "reuse"}
    found = estimates(planned, store)
    assert found["table3/standard/seed=1"].seconds == stored and found["table3/standard/seed=1"].runs == 1
    # implicit has no stored run of its own: the nearest kind is the same env, control and architecture
    assert found["table3/implicit/seed=0"].source.endswith("any pre-training")
    assert plan(jobs, store, force=True)[0].action == "run"
    rows = {r["variant"]: r for r in summary_rows(planned, found)}
    assert (rows["standard"]["run"], rows["standard"]["done"], rows["new"]["reuse"]) == (1, 1, 2)


def test_dry_run_writes_nothing_and_lists_every_variant(tmp_path: Path) -> None:
    path = tiny(tmp_path)
    results = tmp_path / "results"
    out = CliRunner().invoke(app, ["train", "table3", "--experiments", str(path), "--results", str(results),
                                   "--dry-run", "--no-mlflow"])
    assert out.exit_code == 0, out.output
    assert "table3 / standard" in out.output and "table3 / implicit" in out.output
    assert "4 jobs to run" in out.output and "nothing started" in out.output
    assert not results.exists()


def test_dry_run_leaves_a_populated_store_as_it_was(tmp_path: Path) -> None:
    path = tiny(tmp_path)
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(path), ["table3"], scale="full", seed=0), Store(results))
    (results / "runs" / ".tmp-leftover").mkdir()  # a stopped writer's leftover: a real run would clean it

    def snapshot() -> dict[str, tuple[int, int]]:
        return {str(p.relative_to(results)): (p.stat().st_mtime_ns, p.stat().st_size) for p in results.rglob("*")}

    before = snapshot()
    for args in (["--force"], ["--skip-failed"], []):
        out = CliRunner().invoke(app, ["train", "table3", "--experiments", str(path), "--results", str(results),
                                       "--dry-run", "--no-mlflow", *args])
        assert out.exit_code == 0, out.output
    assert snapshot() == before


def test_a_cached_pre_training_is_not_planned_again_even_forced(tmp_path: Path) -> None:
    from dataclasses import replace

    experiments = load_experiments(tiny(tmp_path))
    store = Store(tmp_path / "results")
    jobs = [replace(job, cache_only=True) for job in expand(experiments, ["table3"], scale="full", seed=0,
                                                            variants=["implicit"])]
    assert [p.action for p in plan(jobs, store)] == ["run"]
    run_jobs(jobs, store)
    assert [p.action for p in plan(jobs, store, force=True)] == ["cached"]


def test_a_retry_of_a_failed_run_is_priced_from_its_own_try(tmp_path: Path) -> None:
    import json

    experiments = load_experiments(tiny(tmp_path))
    store = Store(tmp_path / "results")
    run_jobs(expand(experiments, ["table3"], scale="full", variants=["standard"]), store)
    manifest_file = store.run_dir("table3", "standard", 1) / "manifest.json"
    manifest = json.loads(manifest_file.read_text())
    manifest.update(status="failed", wall_s=0.25, reason="PretrainingFailed: no attempt passed")
    manifest_file.write_text(json.dumps(manifest))  # a failed try of the same job (same run id)
    jobs = expand(experiments, ["table3"], scale="full", variants=["standard"])
    planned = plan(jobs, store)
    assert [p.action for p in planned] == ["done", "run"]
    found = estimates(planned, store)
    assert found["table3/standard/seed=1"].seconds == 0.25 and found["table3/standard/seed=1"].retry
    row = summary_rows(planned, found)[0]
    assert row["retries"] == 1 and row["hours"] == 0.25 / 3600 and "1 retry of failed tries" in row["source"]
    assert [p.action for p in plan(jobs, store, skip_failed=True)] == ["done", "done"]
    manifest.update(reason="RuntimeError: the disk was full")  # resumes from its checkpoint: not a repeat
    manifest_file.write_text(json.dumps(manifest))
    found = estimates(plan(jobs, store), store)
    assert not found["table3/standard/seed=1"].retry and found["table3/standard/seed=1"].source == "table3/standard"


def test_a_copied_run_prices_its_own_variant_with_the_training_it_copies(tmp_path: Path) -> None:
    experiments = load_experiments(tiny(tmp_path))
    store = Store(tmp_path / "results")
    # table2 "new" seed 0 is a copy of table3 "implicit" seed 0: its variant has no training of its own
    run_jobs(expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"])
             + expand(experiments, ["table2"], scale="full", seed=0, variants=["new"]), store)
    copied = store.manifest(store.run_dir("table2", "new", 0))
    assert copied["reused_from"] and copied["wall_s"] == store.manifest(store.run_dir("table3", "implicit", 0))["wall_s"]
    planned = plan(expand(experiments, ["table2"], scale="full", seed=1, variants=["new"]), store)
    assert [p.action for p in planned] == ["run"]
    found = estimates(planned, store)["table2/new/seed=1"]
    assert (found.source, found.seconds, found.runs) == ("table2/new", copied["wall_s"], 1)


def test_a_retry_of_a_failed_gate_is_priced_at_nothing_while_its_attempts_are_cached(tmp_path: Path) -> None:
    import shutil

    spec_file = dict(TINY_FILE, experiments={"table5": {**TINY_FILE["experiments"]["table5"], "overrides": {
        "pretrain": {"method": "explicit", "gate_methods": ["explicit"]}}}})
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(spec_file))
    experiments = load_experiments(path)
    store = Store(tmp_path / "results")
    jobs = expand(experiments, ["table5"], scale="full", seed=0)
    tried = run_jobs(jobs, store)  # the tiny explicit pre-training fails the success test
    assert tried.count("failed") == 2 and all(o.reason.startswith("PretrainingFailed") for o in tried.failed)
    planned = plan(jobs, store)
    assert [p.action for p in planned] == ["run", "run"]
    found = estimates(planned, store)
    assert all(found[p.job.name].retry and found[p.job.name].seconds == 0.0 for p in planned)
    assert "0 s: their gates' attempts are cached and fail" in summary_rows(planned, found)[0]["source"]
    shutil.rmtree(store.root / "cache")  # without its attempts the rerun computes them again: priced as the try took
    found = estimates(plan(jobs, store), store)
    walls = {p.job.name: store.manifest(store.run_dir("table5", p.job.spec.variant, 0))["wall_s"] for p in planned}
    assert {name: e.seconds for name, e in found.items()} == walls


def test_a_job_with_a_checkpoint_is_priced_at_its_own_pace_for_the_steps_left(tmp_path: Path) -> None:
    experiments = load_experiments(tiny(tmp_path))
    store = Store(tmp_path / "results")
    jobs = expand(experiments, ["table3"], scale="full", seed=0, variants=["standard"])
    steps = jobs[0].spec.ddqn.steps
    job_checkpoint(jobs[0], store).save({"step": 2, "wall_s": 10.0})  # 5 s a step so far
    planned = plan(jobs, store)
    found = estimates(planned, store)[jobs[0].name]
    assert (found.source, found.seconds, found.retry) == ("checkpoint", 5.0 * (steps - 2), False)
    assert "1 resuming from checkpoints" in summary_rows(planned, {jobs[0].name: found})[0]["source"]
    stale = job_checkpoint(jobs[0], store)
    Checkpoint(stale.file, key="an older run id", every_s=0.0).save({"step": 2, "wall_s": 10.0})
    assert estimates(plan(jobs, store), store)[jobs[0].name] is None  # not resumed, and nothing stored to price from
