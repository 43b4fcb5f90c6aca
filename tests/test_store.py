"""The result store (ncactl.store): run folders, keyed rows, the pre-training cache, and the rule
that no other module reads or writes files under results/ (issue 25, item 4)."""

from __future__ import annotations

import ast
import io
import json
from pathlib import Path

import pandas as pd
import pytest

from ncactl.store import FULL_SCALE, RunRecorder, Store, StoreError, read_run, run_id, run_table, training_key
from tests.source_rules import offenders, rule_hits

FILE_METHODS = {"read_text", "write_text", "read_bytes", "write_bytes", "mkdir", "unlink", "rmdir", "touch",
                "to_parquet", "to_csv", "savefig"}
"""Methods that read or write a file (``Path.replace`` and ``rename`` are left out: strings and
frames have methods of those names; ``os.replace`` is caught below)."""
FILE_FUNCTIONS = {("pq", "read_table"), ("pq", "write_table"), ("pd", "read_parquet"), ("pd", "read_csv"),
                  ("json", "load"), ("json", "dump"), ("shutil", "copyfile"), ("shutil", "copytree"),
                  ("shutil", "rmtree"), ("os", "replace"), ("os", "open")}
ALLOWED = {
    "store.py": "the store: the only module that reads or writes results/",
    "specs.py": "reads the spec file (experiments.yaml), which lives outside results/",
    "cli.py": "reads experiment names from experiments.yaml for help texts",
    "machine.py": "reads /proc/cpuinfo",
    "animation.py": "writes the GIF where --gif says (any path)",
    "report": "writes the report folder it is handed (--out may lie anywhere; Store.report_folder names the default)",
}


def file_io(node: ast.Call) -> str | None:
    """The file I/O a call does, by the rules above: open(), the file methods, the file functions,
    and torch.load / torch.save of anything but an in-memory buffer (the store hands weights over
    as ``io.BytesIO``)."""
    func = node.func
    if isinstance(func, ast.Name) and func.id == "open":
        return "open()"
    if not isinstance(func, ast.Attribute):
        return None
    owner = func.value.id if isinstance(func.value, ast.Name) else None
    if (owner, func.attr) in FILE_FUNCTIONS:
        return f"{owner}.{func.attr}()"
    if owner == "torch" and func.attr in ("load", "save"):
        target = node.args[0 if func.attr == "load" else 1] if node.args else None
        in_memory = (isinstance(target, ast.Call) and not (isinstance(target.func, ast.Name) and target.func.id == "Path")
                     or isinstance(target, ast.Name) and target.id == "buffer")
        return None if in_memory else f"torch.{func.attr}() of a path"
    return f".{func.attr}()" if func.attr in FILE_METHODS else None


def test_no_module_but_the_store_reads_or_writes_files() -> None:
    found = offenders(file_io, ALLOWED)
    assert found == {}, f"file I/O outside ncactl/store.py (route it through a store method): {found}"


def test_the_scan_sees_the_kinds_of_file_io_it_forbids(tmp_path: Path) -> None:
    """The rule above must be able to fail: each forbidden call is found, an in-memory one is not."""
    source = ("import torch, json, pyarrow.parquet as pq\n"
              "def f(folder, state, buffer):\n"
              "    open(folder / 'a')\n"
              "    (folder / 'b.json').read_text()\n"
              "    pq.read_table(folder / 'c.parquet')\n"
              "    torch.load(folder / 'model.pt')\n"
              "    torch.load(io.BytesIO(b''))\n"
              "    torch.load(Path('model.pt'))\n"
              "    torch.save(state, buffer)\n"
              "    frame.to_parquet(folder / 'd.parquet')\n")
    assert rule_hits(file_io, source, tmp_path) == [
        "open()", ".read_text()", "pq.read_table()", "torch.load() of a path", "torch.load() of a path", ".to_parquet()"]


def commit(store: Store, spec, seed: int = 0, **tables) -> Path:
    recorder = RunRecorder()
    recorder.logger("train")(1, {"train/td_loss": 0.5})
    recorder.add_eval("validation", 1, 0, 2**31 + 5, 12.0, 12)
    recorder.tables.update(tables)
    return store.commit_run(spec, seed, recorder, status="done", started=0.0, model=b"weights", summary={"x": 1})


def test_a_committed_run_folder_is_complete_and_found_by_path_and_by_run_id(tiny_spec, tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    store.ensure_writable()
    folder = commit(store, tiny_spec, seed=3, lattice=pd.DataFrame({"value": [0.5, 1.5]}))
    assert folder == store.run_dir(tiny_spec.experiment, tiny_spec.variant, 3)
    assert {p.name for p in folder.iterdir()} == {"spec.json", "manifest.json", "metrics.parquet", "evals.parquet",
                                                   "lattice.parquet", "model.pt"}
    data = read_run(folder)
    assert data["manifest"]["run_id"] == run_id(tiny_spec, 3) and data["manifest"]["summary"] == {"x": 1}
    assert data["metrics"].to_dict("records") == [{"stage": "train", "step": 1, "key": "train/td_loss", "value": 0.5}]
    assert data["evals"]["score"].tolist() == [12.0]
    assert run_table(folder, "lattice")["value"].tolist() == [0.5, 1.5] and run_table(folder, "reach") is None
    assert store.is_done(tiny_spec, 3) and not store.is_done(tiny_spec, 4)
    assert store.find_run(str(folder)) == folder == store.find_run(run_id(tiny_spec, 3))
    with pytest.raises(StoreError, match="no run folder or run id"):
        store.find_run("0123abcd")
    assert not list(folder.parent.glob(".tmp-*"))


def test_run_id_follows_spec_seed_and_code_while_the_training_key_ignores_names(make_spec) -> None:
    spec = make_spec()
    renamed = spec.model_copy(update={"experiment": "other", "variant": "v"})
    assert run_id(spec, 0) == run_id(make_spec(), 0) != run_id(spec, 1)
    assert run_id(spec, 0) != run_id(make_spec({"ddqn": {"lr": 0.5}}), 0)
    assert run_id(spec, 0) != run_id(renamed, 0) and training_key(spec, 0) == training_key(renamed, 0)


def test_keyed_rows_are_added_beside_the_stored_ones_never_replacing_them(tiny_spec, tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    store.ensure_writable()
    folder = commit(store, tiny_spec)
    first = pd.DataFrame({"weights": "final", "eval_seed": 0, "score": [1.0, 2.0]})
    assert store.add_run_rows(folder, "robustness", first, ["weights", "eval_seed"])[1]
    again = first.assign(score=[9.0, 9.0])
    stored, added = store.add_run_rows(folder, "robustness", again, ["weights", "eval_seed"])
    assert not added and stored["score"].tolist() == [1.0, 2.0]
    store.add_run_rows(folder, "robustness", first.assign(eval_seed=1, score=[3.0, 4.0]), ["weights", "eval_seed"])
    assert store.run_rows(folder, "robustness", {"eval_seed": 1})["score"].tolist() == [3.0, 4.0]
    assert store.run_rows(folder, "robustness", {"eval_seed": 2}) is None
    assert run_table(folder, "robustness")["score"].tolist() == [1.0, 2.0, 3.0, 4.0]


def test_the_pretrain_cache_hands_back_what_was_committed(tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    store.ensure_writable()
    metrics = pd.DataFrame({"stage": ["pretrain"], "step": [1], "key": ["pretrain/xi"], "value": [2.5]})
    assert store.cached_pretrain("k") is None
    cached = store.commit_pretrain("k", b"\x00weights", metrics, {"final_xi": 2.5})
    assert store.cached_pretrain("k") == cached
    assert store.pretrain_info(cached) == {"final_xi": 2.5}
    weights = store.pretrain_weights(cached)
    assert isinstance(weights, io.BytesIO) and weights.read() == b"\x00weights"
    pd.testing.assert_frame_equal(store.pretrain_metrics(cached), metrics)
    assert store.commit_pretrain("k", b"other", metrics, {}) == cached  # content-hashed: the first stays
    assert store.pretrain_info(cached) == {"final_xi": 2.5}


def test_each_scale_has_its_own_report_folder_and_findings_the_ising_study_one(tmp_path: Path) -> None:
    root = tmp_path / "results"
    full, smoke = Store(root), Store(root, "smoke")
    assert full.scale == FULL_SCALE and full.report_folder() == root / "report"
    assert smoke.report_folder() == root / "scales" / "smoke" / "report"
    assert full.findings() is None
    (root / "scales" / "smoke").mkdir(parents=True)
    (root / "scales" / "smoke" / "FINDINGS.md").write_text("\n## Findings\n\ntext\n")
    assert smoke.findings() == "## Findings\n\ntext" and full.findings() is None
    folder = smoke.write_ising(pd.DataFrame({"L": [8], "xi": [1.0]}), pd.DataFrame({"r": [1], "c": [0.5]}))
    assert folder == root / "ising" and json.dumps(sorted(p.name for p in folder.iterdir())) == '["profiles.parquet", "scan.parquet"]'
    assert pd.read_parquet(folder / "scan.parquet")["xi"].tolist() == [1.0]
    assert smoke.ising_figures_folder() == full.ising_figures_folder() == root / "report" / "figures"


def test_clean_partial_removes_what_killed_writers_left(tiny_spec, tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    store.ensure_writable()
    folder = commit(store, tiny_spec)
    leftover = folder.parent / f".tmp-{folder.name}-deadbeef"
    leftover.mkdir()
    (store.cache / ".tmp-key-deadbeef").mkdir()
    assert store.clean_partial() == 2
    assert not leftover.exists() and folder.is_dir()
