"""The README's data one-liners (issue 24): each one, for each table kind, on a tiny store."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from ncactl.commands.evaluation import evaluate_run, reach_of_run
from ncactl.protocol import expand, run_jobs
from ncactl.specs import load_experiments
from ncactl.store import PARTITION_KEYS, Store, append_rows, find_rows
from tests.test_protocol import TINY_FILE

README = Path(__file__).resolve().parents[1] / "README.md"
KINDS = ("metrics", "evals", "lattice", "reach", "robustness")


def one_liners() -> list[str]:
    """The code lines of the README block marked ``<!-- data-one-liners -->`` (without ``kind =``)."""
    block = re.search(r"<!-- data-one-liners -->\s*```python\n(.*?)```", README.read_text(), re.S)
    assert block, "README lost its data one-liners block"
    return [line for line in block.group(1).splitlines() if line.strip() and not line.startswith("kind =")]


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    """Two trained runs, one of them evaluated and its input reach measured: every table kind."""
    root = tmp_path_factory.mktemp("data")
    path = root / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    store = Store(root / "results")
    assert not run_jobs(expand(load_experiments(path), ["table3"], scale="full", seed=0), store).failed
    folder = str(store.run_folders()[0])
    evaluate_run(folder, store, episodes=2, max_steps=20, condition="clean", weights="final", gif=None, seed=3)
    reach_of_run(folder, store, samples=16, weights="final", seed=4)
    return store


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("line", one_liners())
def test_each_readme_one_liner_reads_each_table_kind(store: Store, kind: str, line: str, monkeypatch) -> None:
    monkeypatch.chdir(store.root.parent)
    scope: dict = {"kind": kind}
    exec(line, scope)  # noqa: S102 - the README's own line, as a user would paste it
    result = scope.get("frame", scope.get("table"))
    frame = result.to_pandas() if isinstance(result, pa.Table) else result
    files = sorted(store.runs.glob(f"*/*/*/{kind}.parquet"))
    assert files and len(frame) == sum(pq.read_metadata(f).num_rows for f in files)
    assert set(PARTITION_KEYS) <= set(frame.columns)
    assert set(frame["experiment"].astype(str)) == {"table3"} and set(frame["seed"].astype(int)) == {0}


def test_no_table_has_a_partition_column_or_a_second_string_type(store: Store) -> None:
    for path in store.runs.glob("*/*/*/*.parquet"):
        schema = pq.read_schema(path)
        assert not set(schema.names) & set(PARTITION_KEYS), path
        assert not any(pa.types.is_large_string(field.type) for field in schema), path


def test_a_stored_seed_column_is_read_and_extended_as_eval_seed(tmp_path: Path) -> None:
    """reach.parquet from before the rename: its sampling seed was a column named ``seed``."""
    path = tmp_path / "reach.parquet"
    old = pa.table({"weights": pa.array(["final"], pa.large_string()), "seed": [0], "r2": [0.5]})
    pq.write_table(old, path)
    assert find_rows(path, {"weights": "final", "eval_seed": 0})["r2"].tolist() == [0.5]
    append_rows(path, pd.DataFrame({"weights": ["best"], "eval_seed": [1], "r2": [0.25]}), ["weights", "eval_seed"])
    stored = pq.read_table(path)
    assert stored.schema.names == ["weights", "eval_seed", "r2"] and stored.schema.field("weights").type == pa.string()
    assert stored.column("eval_seed").to_pylist() == [0, 1]
