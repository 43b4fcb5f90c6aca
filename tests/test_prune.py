"""``ncactl prune``: it lists the runs the report leaves out as stale, removes them only with --yes,
and never touches a current run (a failed one included) or another experiment's runs."""

from __future__ import annotations

from pathlib import Path

import yaml
from typer.testing import CliRunner

from ncactl.cli import app
from ncactl.protocol import expand, run_jobs
from ncactl.specs import load_experiments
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


def test_prune_lists_then_removes_only_the_runs_gone_from_the_file(tmp_path: Path) -> None:
    path, store = _stored(tmp_path)
    before = _folders(store)
    shrunk = {**TINY_FILE, "experiments": {**TINY_FILE["experiments"],
                                           "table3": {**TINY_FILE["experiments"]["table3"], "variants": ["implicit"]}}}
    path.write_text(yaml.safe_dump(shrunk))
    args = ["prune", "--experiments", str(path), "--results", str(store.root)]

    listed = CliRunner().invoke(app, args)
    assert listed.exit_code == 0, listed.output
    assert "experiment=table3/variant=standard/seed=0: stale, no longer in experiments.yaml" in listed.output
    assert "1 stale run folders" in listed.output and "nothing removed" in listed.output
    assert _folders(store) == before

    other = CliRunner().invoke(app, [*args, "table2", "--yes"])  # table2's runs are current: nothing to remove
    assert other.exit_code == 0 and "0 stale run folders removed" in other.output
    assert _folders(store) == before

    removed = CliRunner().invoke(app, [*args, "--yes"])
    assert removed.exit_code == 0, removed.output
    assert _folders(store) == [f for f in before if "variant=standard" not in f]
    assert not list(store.runs.glob("experiment=*/variant=*/.trash-*"))


def test_prune_removes_runs_of_a_changed_spec_and_rejects_unknown_names(tmp_path: Path) -> None:
    path, store = _stored(tmp_path)
    changed = {**TINY_FILE, "variants": {**TINY_FILE["variants"], "old": {"nca": {"pre_process": False, "post_process": False,
                                                                                  "fire_rate": 0.25}}}}
    path.write_text(yaml.safe_dump(changed))
    args = ["prune", "--experiments", str(path), "--results", str(store.root)]
    removed = CliRunner().invoke(app, [*args, "--yes"])
    assert removed.exit_code == 0, removed.output
    assert "experiment=table2/variant=old/seed=0: stale, its spec or code version differs" in removed.output
    assert not any("variant=old" in f for f in _folders(store)) and len(_folders(store)) == 2

    unknown = CliRunner().invoke(app, [*args, "tabel3"])
    assert unknown.exit_code != 0 and "unknown experiment 'tabel3'" in unknown.output
