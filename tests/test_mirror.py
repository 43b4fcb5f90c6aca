"""The MLflow mirror (issue 24): what a mirrored run holds, checked through ``mlflow.search_runs``."""

from __future__ import annotations

import json
from pathlib import Path

import mlflow
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from mlflow.tracking import MlflowClient

from ncactl.mirror import CURVE_POINTS, artifact_root, params_of, summary_metrics, thin
from ncactl.protocol import expand, run_jobs
from ncactl.specs import load_experiments
from ncactl.store import Store, mirror_to_mlflow
from tests.test_protocol import TINY_FILE


@pytest.fixture
def smoke_store(tmp_path: Path) -> Store:
    """A smoke store with one DDQN and one ES run (table5: explicit pre-training, then each)."""
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    store = Store(tmp_path / "results", "smoke")
    summary = run_jobs(expand(load_experiments(path), ["table5"], scale="smoke"), store)
    assert summary.count("done") == 2 and not summary.failed
    return store


def test_a_mirrored_run_has_summary_tags_times_params_and_artifacts(smoke_store: Store) -> None:
    uri = f"sqlite:///{smoke_store.root / 'mlflow.db'}"
    seen = []
    assert mirror_to_mlflow(smoke_store, uri, progress=lambda done, total: seen.append((done, total))) == 2
    assert seen == [(1, 2), (2, 2)]
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(search_all_experiments=True).set_index("tags.variant")
    assert sorted(runs.index) == ["ddqn", "es"]
    for variant, run in runs.iterrows():
        folder = smoke_store.run_dir("table5", variant, 0)
        manifest = json.loads((folder / "manifest.json").read_text())
        assert run["metrics.summary/success"] == float(manifest["summary"]["success"])
        assert run["metrics.summary/propensity"] == float(manifest["summary"]["propensity"])
        for tag in ("scale", "training_key", "code_version", "git_commit", "run_id"):
            assert run[f"tags.{tag}"] == str(manifest[tag]), tag
        assert run["tags.scale"] == "smoke" and run["tags.reused_from"] == ""
        assert run["start_time"] == pd.Timestamp(int(1000 * manifest["started"]), unit="ms", tz="UTC")
        assert run["end_time"] == pd.Timestamp(int(1000 * manifest["finished"]), unit="ms", tz="UTC")
        other = "es" if variant == "ddqn" else "ddqn"
        assert not any(c.startswith(f"params.{other}.") and pd.notna(run[c]) for c in runs.columns), variant
        assert pd.notna(run[f"params.{variant}.lr" if variant == "ddqn" else "params.es.mu"])
        artifacts = Path(run["artifact_uri"].removeprefix("file://"))
        assert artifacts.is_absolute() and artifacts.is_relative_to(smoke_store.root / "mlartifacts")
        assert sorted(p.name for p in artifacts.iterdir()) == sorted(p.name for p in folder.iterdir())
    ddqn = runs.loc["ddqn"]
    stored = pq.read_table(smoke_store.run_dir("table5", "ddqn", 0) / "metrics.parquet").to_pandas()
    history = MlflowClient(tracking_uri=uri).get_metric_history(ddqn["run_id"], "validation/score")
    assert len(history) == int((stored["key"] == "validation/score").sum()) > 0
    assert (smoke_store.root / "mlflow.log").is_file()  # MLflow's own lines go there


def test_thin_keeps_validation_whole_and_the_ends_of_a_long_curve() -> None:
    long = pd.DataFrame({"stage": "train", "step": range(1000), "key": "train/td_loss", "value": range(1000)})
    validation = long.assign(key="validation/score")
    short = long.head(10).assign(key="train/q_mean")
    thinned = thin(pd.concat([long, validation, short]), points=50)
    counts = thinned.groupby("key").size()
    assert counts.to_dict() == {"train/td_loss": 50, "validation/score": 1000, "train/q_mean": 10}
    loss = thinned[thinned["key"] == "train/td_loss"]["step"]
    assert loss.iloc[0] == 0 and loss.iloc[-1] == 999 and loss.is_monotonic_increasing
    assert CURVE_POINTS >= 100


def test_params_leave_out_the_algorithm_a_run_did_not_use() -> None:
    spec = {"stage": "train", "control": "ddqn", "ddqn": {"lr": 1}, "es": {"mu": 4}, "nca": {"height": 8}}
    assert set(params_of(spec)) == {"stage", "control", "ddqn.lr", "nca.height"}
    assert set(params_of({**spec, "control": "es"})) == {"stage", "control", "es.mu", "nca.height"}
    assert set(params_of({**spec, "stage": "pretrain"})) == {"stage", "control", "nca.height"}


def test_summary_booleans_become_0_or_1_and_text_becomes_tags() -> None:
    metrics, tags = summary_metrics({"success": True, "propensity": False, "max_score": 12.5,
                                     "first_above_high": float("nan"), "arch": "new"})
    assert metrics == {"summary/success": 1.0, "summary/propensity": 0.0, "summary/max_score": 12.5}
    assert tags == {"summary.arch": "new"}


def test_the_artifact_root_sits_beside_a_sqlite_database(tmp_path: Path) -> None:
    assert artifact_root(f"sqlite:///{tmp_path / 'm.db'}") == (tmp_path / "mlartifacts").as_uri()
    assert artifact_root("http://localhost:5000") is None
