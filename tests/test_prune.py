"""``ncactl prune``: it lists the runs the report leaves out as stale, removes them only with --yes,
and never touches a current run, another experiment's runs, a folder a job is writing, a folder
whose manifest it cannot read, or the one folder holding a training a current job still copies."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from typer.testing import CliRunner

from ncactl.cli import app
from ncactl.protocol import expand, run_jobs
from ncactl.specs import deep_merge, load_experiments
from ncactl.store import Store
from tests.test_protocol import TINY_FILE


def _stored(tmp_path: Path) -> tuple[Path, Store]:
    """table3 (standard, implicit) and table2/old, seed 0, trained into a tiny store."""
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    experiments = load_experiments(path)
    store = Store(tmp_path / "results")
    jobs = expand(experiments, ["table3"], scale="full", seed=0) + \
        expand(experiments, ["table2"], scale="full", seed=0, variants=["old"])
    assert not run_jobs(jobs, store).failed
    return path, store


def _folders(store: Store) -> list[str]:
    return [str(f.relative_to(store.runs)) for f in store.run_folders()]


def _prune(path: Path, store: Store, *args: str):
    return CliRunner().invoke(app, ["prune", "--experiments", str(path), "--results", str(store.root), *args])


def _without_table2_old() -> dict:
    return deep_merge(TINY_FILE, {"experiments": {"table2": {"variants": ["new", "new-no-pre-process", "new-no-post-process"]}}})


def test_prune_lists_then_removes_only_the_runs_gone_from_the_file(tmp_path: Path) -> None:
    path, store = _stored(tmp_path)
    before = _folders(store)
    path.write_text(yaml.safe_dump(_without_table2_old()))

    listed = _prune(path, store)
    assert listed.exit_code == 0, listed.output
    assert "experiment=table2/variant=old/seed=0: stale, no longer in experiments.yaml" in listed.output
    assert "1 stale run folder at scale full; nothing removed" in listed.output
    assert _folders(store) == before

    other = _prune(path, store, "table3", "--yes")  # table3's runs are current: nothing to remove
    assert other.exit_code == 0 and "0 stale run folders at scale full: 0 removed" in other.output
    assert _folders(store) == before

    removed = _prune(path, store, "--yes")
    assert removed.exit_code == 0, removed.output
    assert "1 removed" in removed.output
    assert _folders(store) == [f for f in before if "variant=old" not in f]
    assert not list(store.runs.glob("experiment=*/variant=*/.trash-*"))


def test_prune_removes_runs_of_a_changed_spec_and_rejects_unknown_names(tmp_path: Path) -> None:
    path, store = _stored(tmp_path)
    path.write_text(yaml.safe_dump(deep_merge(TINY_FILE, {"variants": {"old": {"nca": {"fire_rate": 0.25}}}})))
    removed = _prune(path, store, "--yes")
    assert removed.exit_code == 0, removed.output
    assert "experiment=table2/variant=old/seed=0: stale, its spec or code version differs" in removed.output
    assert not any("variant=old" in f for f in _folders(store)) and len(_folders(store)) == 2

    unknown = _prune(path, store, "tabel3")
    assert unknown.exit_code != 0 and "unknown experiment 'tabel3'" in unknown.output


def test_prune_keeps_a_folder_a_job_writes_and_one_it_cannot_read(tmp_path: Path) -> None:
    path, store = _stored(tmp_path)
    path.write_text(yaml.safe_dump(_without_table2_old()))
    broken = store.run_dir("table3", "standard", 0) / "manifest.json"
    broken.write_text("{not json")
    with store._job_lock("table2", "old", "0"):
        busy = _prune(path, store, "--yes")
    assert busy.exit_code == 0, busy.output
    assert "left in place: a job is writing it now" in busy.output and "0 removed" in busy.output
    assert "experiment=table3/variant=standard/seed=0: manifest unreadable" in busy.output
    assert len(_folders(store)) == 3


def test_prune_keeps_the_one_folder_holding_a_training_a_current_job_copies(tmp_path: Path) -> None:
    """table2/old moves to a new experiment `moved`: its folder is stale, but `moved` has not
    copied it yet, so it is kept; once `moved` copied it, it goes."""
    path, store = _stored(tmp_path)
    moved = deep_merge(_without_table2_old(), {"experiments": {"moved": {"variants": ["old"]}}})
    path.write_text(yaml.safe_dump(moved))
    kept = _prune(path, store, "--yes")
    assert kept.exit_code == 0, kept.output
    assert "holds the training of moved/old seed 0" in kept.output and "0 removed" in kept.output
    assert run_jobs(expand(load_experiments(path), ["moved"], scale="full", seed=0), store).count("reused") == 1
    gone = _prune(path, store, "--yes")
    assert "1 removed" in gone.output
    assert json.loads((store.run_dir("moved", "old", 0) / "manifest.json").read_text())["status"] == "done"
