"""Protocol, store and CLI wiring end to end on a tiny experiments file (real processes, real files)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import mlflow
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
import yaml
from typer.testing import CliRunner

from ncactl.cli import app
from ncactl.protocol import expand, run_jobs
from ncactl.specs import deep_merge, load_experiments
from ncactl.store import Store, mirror_to_mlflow, read_run, runs_dataset
from tests.conftest import TINY

TINY_FILE = {
    # ungated: the tiny explicit pre-training fails the success test (tests/test_gating.py gates)
    "defaults": deep_merge(TINY, {"seeds": 2, "env": {"max_steps": 40}, "pretrain": {"steps": 4, "gate_methods": []},
                                  "es": {"generations": 2, "mu": 4, "episodes": 1}}),
    "variants": {"standard": {"pretrain": {"method": "standard"}},
                 "implicit": {"pretrain": {"method": "implicit"}},
                 "explicit": {"pretrain": {"method": "explicit"}},
                 "ddqn": {"control": "ddqn"}, "es": {"control": "es"},
                 "new": {}, "old": {"nca": {"pre_process": False, "post_process": False}},
                 "new-no-pre-process": {"nca": {"pre_process": False}},
                 "new-no-post-process": {"nca": {"post_process": False}},
                 "diverging": {"ddqn": {"lr": 1.0e30}}},
    "experiments": {
        "table3": {"table": "III", "variants": ["standard", "implicit"], "overrides": {"control": "ddqn"}},
        "table2": {"table": "II", "variants": ["new", "new-no-pre-process", "new-no-post-process", "old"]},
        "table5": {"table": "V", "variants": ["ddqn", "es"], "overrides": {"pretrain": {"method": "explicit"}}},
        "faulty": {"variants": ["standard", "diverging"]},
    },
    "scales": {"full": {}, "smoke": {"seeds": 1}},
}


@pytest.fixture
def tiny_file(tmp_path: Path) -> Path:
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    return path


NCACTL = [sys.executable, "-m", "ncactl.cli"]
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def run_ncactl(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``ncactl`` as a real subprocess (one torch thread) and wait for it."""
    return subprocess.run([*NCACTL, *args], capture_output=True, text=True, env=CHILD_ENV, timeout=timeout)


def test_protocol_end_to_end_rerun_is_a_no_op_and_force_reruns(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    jobs = expand(load_experiments(tiny_file), ["table3"], scale="full")
    first = run_jobs(jobs, store)
    assert first.count("done") == 4 and not first.failed
    stamps = {p: store.manifest(p)["finished"] for p in store.run_folders()}
    again = run_jobs(jobs, store)
    assert again.count("skipped") == 4 and again.count("done") == 0
    assert {p: store.manifest(p)["finished"] for p in store.run_folders()} == stamps
    forced = run_jobs(jobs[:1], store, force=True)
    assert forced.count("done") == 1
    changed = [p for p in store.run_folders() if store.manifest(p)["finished"] != stamps[p]]
    assert len(changed) == 1


def test_run_folders_are_complete_and_the_tree_reads_as_one_dataset(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results")
    run_jobs(expand(load_experiments(tiny_file), ["table5"], scale="full"), store)
    folders = store.run_folders()
    assert len(folders) == 4
    for folder in folders:
        names = {p.name for p in folder.iterdir()}
        assert {"spec.json", "manifest.json", "metrics.parquet", "evals.parquet", "model.pt"} <= names
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["status"] == "done" and manifest["git_commit"] and manifest["versions"]["torch"]
        machine = manifest["machine"]  # which CPU the numbers need (issue 23, defect 5)
        assert machine["cpu"] and machine["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert machine["threads"] == 1 and isinstance(machine["kernels"], dict)
        data = read_run(folder)
        assert set(data["metrics"].columns) == {"stage", "step", "key", "value"}
        assert (data["evals"]["stage"] == "validation").all() and len(data["evals"]) > 0
    metrics = runs_dataset(store, "metrics").to_table().to_pandas()
    assert set(metrics["variant"]) == {"ddqn", "es"} and set(metrics["seed"]) == {0, 1}
    everything = runs_dataset(store).to_table()
    expected = sum(pq.read_metadata(p).num_rows for f in folders for p in f.glob("*.parquet"))
    assert everything.num_rows == expected
    assert not list(store.runs.rglob(".tmp-*"))


def test_shared_pretraining_is_computed_once(tiny_file: Path, tmp_path: Path, monkeypatch) -> None:
    """table5's ddqn and es share one explicit pre-training (the pre-training key leaves out the
    control); table3's implicit one is another. Counted: the cache listing alone would look the
    same had the second job pre-trained again."""
    from ncactl import protocol

    calls: list[tuple[str, int]] = []
    real = protocol.pretrain

    def counted(spec, seed, *args, **kwargs):
        calls.append((spec.pretrain.method, seed))
        return real(spec, seed, *args, **kwargs)

    monkeypatch.setattr(protocol, "pretrain", counted)
    store = Store(tmp_path / "results")
    experiments = load_experiments(tiny_file)
    first = run_jobs(expand(experiments, ["table5"], scale="full", seed=0), store)  # in this process
    assert first.count("done") == 2 and calls == [("explicit", 0)]
    assert run_jobs(expand(experiments, ["table5"], scale="full", seed=0), store, force=True).count("done") == 2
    run_jobs(expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"]), store)
    assert calls == [("explicit", 0), ("implicit", 0)]  # forced reruns take the cached weights
    assert len(list(store.cache.iterdir())) == 2


def test_pretrain_of_a_train_experiment_fills_the_cache_and_writes_no_run_folder(tiny_file: Path, tmp_path: Path) -> None:
    runner, results = CliRunner(), tmp_path / "r"
    args = ["table5", "--experiments", str(tiny_file), "--results", str(results), "--seed", "0", "--no-mlflow", "--quiet"]
    result = runner.invoke(app, ["pretrain", *args])
    assert result.exit_code == 0, result.output
    store = Store(results)
    assert store.run_folders() == []
    cached = sorted(p.name for p in store.cache.iterdir())
    assert len(cached) == 1  # ddqn and es of table5 share one explicit pre-training
    again = runner.invoke(app, ["pretrain", *args])
    assert again.exit_code == 0 and "0 done" in again.output and "2 already done" in again.output
    result = runner.invoke(app, ["train", *args])
    assert result.exit_code == 0 and "table5: 2 done" in result.output, result.output  # the summary names its experiment
    assert sorted(p.name for p in store.cache.iterdir()) == cached
    summaries = [store.manifest(folder)["summary"] for folder in store.run_folders()]
    assert sorted(s["control"] for s in summaries) == ["ddqn", "es"]
    info = json.loads((store.cache / cached[0] / "info.json").read_text())
    assert all(s["pretrain_xi"] == info["final_xi"] for s in summaries)


def test_mlflow_mirror_has_one_run_per_job_with_metrics(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), store)
    uri = f"sqlite:///{tmp_path / 'results' / 'mlflow.db'}"
    assert mirror_to_mlflow(store, uri) == 2
    assert mirror_to_mlflow(store, uri) == 0  # already level
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(search_all_experiments=True)
    assert len(runs) == 2
    assert set(runs["tags.variant"]) == {"standard", "implicit"}
    assert runs["metrics.summary/max_score"].notna().all()
    assert runs["params.nca.height"].eq("6").all()


def test_mlflow_unavailable_warns_and_catches_up_later(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), store)
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    with pytest.warns(UserWarning, match="MLflow mirror not updated"):
        assert mirror_to_mlflow(store, f"sqlite:///{blocker / 'mlflow.db'}") == 0
    assert len(store.run_folders()) == 2  # Parquet store intact
    assert mirror_to_mlflow(store, f"sqlite:///{tmp_path / 'ok.db'}") == 2


def test_diverging_job_fails_alone_and_the_cli_exits_1(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    proc = run_ncactl("train", "faulty", "--experiments", str(tiny_file), "--results", str(results),
                      "--scale", "smoke", "--no-mlflow", "--quiet")
    assert proc.returncode == 1, proc.stderr
    assert "failed" in proc.stderr and "diverging" in proc.stderr
    store = Store(results, "smoke")
    statuses = {store.manifest(p)["variant"]: store.manifest(p) for p in store.run_folders()}
    assert statuses["standard"]["status"] == "done"
    assert statuses["diverging"]["status"] == "failed"
    assert "TrainingDiverged" in statuses["diverging"]["reason"]


@pytest.mark.parametrize("mutation, fragment", [
    ("experiments:\n  a: [unclosed", "malformed YAML"),
    ("experiments: {t: {variants: [x]}}\nvariants: {x: {nca: {colour: 1}}}", "nca.colour"),
    ("experiments: {t: {variants: [x]}}\nvariants: {x: {nca: {height: tall}}}", "nca.height"),
    ("experiments: {t: {variants: [x]}}\nvariants: {x: {nca: {height: 0}}}", "nca.height"),
    ("experiments: {t: {variants: [x]}}\nvariants: {x: {nca: {fire_rate: 1.5}}}", "nca.fire_rate"),
    ("experiments: {t: {variants: [x]}}\nvariants: {x: {seeds: -1}}", "seeds"),
    ("experiments: {t: {variants: [nope]}}\nvariants: {x: {}}", "nope"),
])
def test_bad_spec_files_exit_2_with_one_message(tmp_path: Path, mutation: str, fragment: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(mutation)
    result = CliRunner().invoke(app, ["train", "t", "--experiments", str(path), "--results", str(tmp_path / "r")])
    assert result.exit_code == 2
    assert fragment in result.output and "Traceback" not in result.output
    assert not (tmp_path / "r").exists() or not list((tmp_path / "r").rglob("manifest.json"))


def test_unknown_experiment_missing_run_and_unwritable_results_exit_2(tiny_file: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["train", "nope", "--experiments", str(tiny_file), "--results", str(tmp_path)])
    assert result.exit_code == 2 and "unknown experiment 'nope'" in result.output
    result = runner.invoke(app, ["evaluate", str(tmp_path / "missing"), "--results", str(tmp_path)])
    assert result.exit_code == 2 and "no run folder" in result.output
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    result = runner.invoke(app, ["train", "table3", "--experiments", str(tiny_file), "--results", str(blocker)])
    assert result.exit_code == 2 and "not writable" in result.output


def test_evaluate_conditions_store_rows_and_gif(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    folder = store.run_folders()[0]
    runner = CliRunner()
    for condition in ("clean", "noisy-update", "damage", "delete-input:2"):
        result = runner.invoke(app, ["evaluate", str(folder), "--episodes", "2", "--max-steps", "30",
                                     "--condition", condition, "--results", str(store.root)])
        assert result.exit_code == 0, result.output
    rows = pd.read_parquet(folder / "robustness.parquet")
    assert sorted(rows["condition"].unique()) == ["clean", "damage", "delete-input:2", "noisy-update"]
    assert (rows.groupby(["condition", "weights"]).size() == 2).all() and set(rows["weights"]) == {"final", "best"}  # both by default
    assert set(rows["end"]) <= {"cap", "cart", "pole"} and "ends" in result.output
    result = runner.invoke(app, ["evaluate", str(folder), "--condition", "delete-input:9", "--results", str(store.root)])
    assert result.exit_code == 2 and "delete-input" in result.output
    gif = tmp_path / "episode.gif"
    result = runner.invoke(app, ["evaluate", str(folder), "--episodes", "1", "--max-steps", "10", "--gif", str(gif),
                                 "--results", str(store.root)])
    assert result.exit_code == 0, result.output
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


@pytest.fixture
def trained_run(tiny_file: Path, tmp_path: Path) -> Path:
    """One finished tiny run folder (table3 / implicit, seed 0, scale smoke)."""
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    return store.run_folders()[0]


@pytest.mark.parametrize("weights", ["final", "best"])
def test_a_reloaded_model_reproduces_its_stored_validation_scores(trained_run: Path, weights: str) -> None:
    """Save / load round trip: model.pt's final weights are the last validation point's, its best
    weights the best point's (the first of the highest mean); replayed on the stored env seeds they
    score exactly what evals.parquet holds."""
    from ncactl.commands.evaluation import load_controller
    from ncactl.evaluate import run_episodes

    evals = read_run(trained_run)["evals"]
    means = evals.groupby("step")["score"].mean()
    step = means.index[-1] if weights == "final" else means.idxmax()
    stored = evals[evals["step"] == step].sort_values("episode")
    spec, nca = load_controller(trained_run, weights)
    with torch.no_grad():
        replay = run_episodes(nca.stacked(), nca, spec.env.id, stored["env_seed"].to_numpy().reshape(-1, 1),
                              spec.env.max_steps)
    assert replay.score[:, 0].tolist() == stored["score"].tolist()
    assert replay.length[:, 0].tolist() == stored["length"].tolist()


def test_run_protocol_is_callable_without_the_cli(tiny_file: Path, tmp_path: Path) -> None:
    from ncactl.options import ProtocolOptions
    from ncactl.protocol import run_protocol

    started = []
    options = ProtocolOptions(results=tmp_path / "r", scale="smoke", seed=1, variants=("implicit",))
    summary = run_protocol(tiny_file, ["table3"], options, on_start=started.append)
    assert summary.count("done") == 1 and [job.name for job in started[0]] == ["table3@smoke/implicit/seed=1"]
    assert run_protocol(load_experiments(tiny_file), ["table3"], options).count("skipped") == 1
    cached = run_protocol(tiny_file, ["table5"], ProtocolOptions(results=tmp_path / "r", seed=0), stage="pretrain")
    assert [o.status for o in cached.outcomes] == ["done", "skipped"]  # ddqn and es share one pre-training
    assert Store(tmp_path / "r").run_folders() == []  # a train experiment's pre-training fills the cache only


@pytest.mark.parametrize("args, choices", [
    (["evaluate", "{run}", "--weights", "bogus"], ["final", "best"]),
    (["criticality", "reach", "{run}", "--weights", "bogus"], ["final", "best"]),
    (["evaluate", "{run}", "--condition", "bogus"], ["clean", "noisy-update", "damage", "delete-input"]),
    (["evaluate", "{run}", "--condition", "delete-input:7"], ["0..3"]),
    (["train", "table3", "--backend", "bogus"], ["local", "ray"]),
    (["train", "table3", "--scale", "bogus"], ["full", "smoke"]),
    (["train", "table3", "--variant", "bogus"], ["standard", "implicit"]),
    (["train", "bogus"], ["table3", "table2"]),
    (["ablate", "--backend", "bogus"], ["local", "ray"]),
    (["train", "table3", "--device", "bogus"], ["cpu", "cuda"]),
    (["report", "--scale", "bogus", "--no-mlflow"], ["full", "smoke"]),
], ids=["evaluate-weights", "reach-weights", "evaluate-condition", "evaluate-delete-input", "train-backend",
        "train-scale", "train-variant", "train-experiment", "ablate-backend", "train-device", "report-scale"])
def test_every_enumerated_option_rejects_an_unknown_value_with_exit_2_and_the_choices(
        tiny_file: Path, trained_run: Path, tmp_path: Path, args: list[str], choices: list[str]) -> None:
    before = sorted((p.name, p.stat().st_mtime_ns) for p in trained_run.iterdir())
    args = [a.replace("{run}", str(trained_run)) for a in args]
    if args[0] in ("train", "ablate", "report"):
        args += ["--experiments", str(tiny_file)]
    result = CliRunner().invoke(app, [*args, "--results", str(tmp_path / "results")])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and all(choice in result.output for choice in choices), result.output
    assert sorted((p.name, p.stat().st_mtime_ns) for p in trained_run.iterdir()) == before


@pytest.mark.parametrize("args", [
    ["train", "table3"], ["pretrain", "table3"], ["ablate"], ["report", "--no-mlflow"], ["report"], ["sync"],
    ["criticality", "ising", "--size", "8", "--temperatures", "2.0", "--equilibration", "0", "--record", "10"],
], ids=lambda args: "-".join(args[:2]))
@pytest.mark.parametrize("results", ["/proc", "/proc/ncactl-results"])
def test_results_under_proc_exit_2_before_any_work(tiny_file: Path, args: list[str], results: str) -> None:
    extra = ["--experiments", str(tiny_file)] if args[0] in ("train", "pretrain", "ablate", "report") else []
    result = CliRunner().invoke(app, [*args, *extra, "--results", results])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert "not writable" in result.output or "no results directory" in result.output, result.output


@pytest.mark.parametrize("gif", ["/proc/episode.gif", "/proc/ncactl/episode.gif", "{run}"])
def test_an_unwritable_gif_path_exits_2_before_any_episode_runs(trained_run: Path, gif: str) -> None:
    result = CliRunner().invoke(app, ["evaluate", str(trained_run), "--gif", gif.replace("{run}", str(trained_run)),
                                      "--episodes", "1", "--max-steps", "5"])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert "episode.gif" in result.output or "is a folder" in result.output, result.output
    assert not (trained_run / "robustness.parquet").exists()  # no episode ran


def test_help_lists_every_command() -> None:
    """Each command is a row of the help's command panel (a substring test could not fail for
    "train", which "pretrain" contains)."""
    result = CliRunner().invoke(app, ["--help"], env={"TERMINAL_WIDTH": "120", "COLUMNS": "120"})
    assert result.exit_code == 0, result.output
    listed = re.findall(r"^\W*([a-z]+)\s{2,}\S", result.output.split("Commands")[1], flags=re.MULTILINE)
    assert listed == ["pretrain", "train", "ablate", "evaluate", "report", "sync", "prune", "criticality"], result.output


def test_each_scale_has_its_own_run_tree_and_shares_the_pretrain_cache(tiny_file: Path, tmp_path: Path) -> None:
    experiments, root = load_experiments(tiny_file), tmp_path / "results"
    full, smoke = Store(root), Store(root, "smoke")
    run_jobs(expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"]), full)
    cached = sorted(p.name for p in full.cache.iterdir())
    at_smoke = run_jobs(expand(experiments, ["table3"], scale="smoke", seed=0, variants=["implicit"]), smoke)
    assert at_smoke.count("done") == 1  # not "skipped", not "busy": a different job
    assert full.run_folders() != smoke.run_folders()
    assert len(full.run_folders()) == len(smoke.run_folders()) == 1
    assert smoke.manifest(smoke.run_folders()[0])["scale"] == "smoke"
    assert full.manifest(full.run_folders()[0])["scale"] == "full"
    assert sorted(p.name for p in full.cache.iterdir()) == cached  # same pre-training, computed once
    assert [s.scale for s in full.scales()] == ["full", "smoke"]
    assert mirror_to_mlflow(full, f"sqlite:///{tmp_path / 'm.db'}") == 2


def test_variant_option_runs_only_that_variant_and_rejects_unknown_ones(tiny_file: Path, tmp_path: Path) -> None:
    runner, results = CliRunner(), tmp_path / "r"
    args = ["--experiments", str(tiny_file), "--results", str(results), "--seed", "0", "--no-mlflow", "--quiet"]
    result = runner.invoke(app, ["train", "table3", "--variant", "implicit", *args])
    assert result.exit_code == 0, result.output
    assert [p.parent.name for p in Store(results).run_folders()] == ["variant=implicit"]
    result = runner.invoke(app, ["train", "table3", "--variant", "bogus", *args])
    assert result.exit_code == 2 and "bogus" in result.output


def test_a_training_shared_by_two_experiments_runs_once_and_is_copied(tiny_file: Path, tmp_path: Path) -> None:
    """table2/new is table3/implicit in the tiny file (implicit pre-training, DDQN, new architecture)."""
    from ncactl.protocol import execute, split_duplicates
    from ncactl.store import training_key

    experiments = load_experiments(tiny_file)
    shared = expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"]) + \
        expand(experiments, ["table2"], scale="full", seed=0, variants=["new"])
    assert training_key(shared[0].spec, 0) == training_key(shared[1].spec, 0)
    assert split_duplicates(shared) == ([shared[0]], [(shared[1], shared[0])])
    # the premise: trained separately (no reuse), the two give the same numbers
    alone = [Store(tmp_path / name) for name in ("a", "b")]
    for store, job in zip(alone, shared, strict=True):
        store.ensure_writable()
        assert execute(job, store).status == "done"
    separate = [read_run(s.run_folders()[0]) for s in alone]
    pd.testing.assert_frame_equal(separate[0]["evals"], separate[1]["evals"])
    pd.testing.assert_frame_equal(separate[0]["metrics"], separate[1]["metrics"])

    store = Store(tmp_path / "results")
    outcomes = run_jobs(shared + expand(experiments, ["table3"], scale="full", seed=0, variants=["standard"]), store)
    assert sorted(o.status for o in outcomes.outcomes) == ["done", "done", "reused"]
    copy = store.run_dir("table2", "new", 0)
    manifest = store.manifest(copy)
    assert manifest["reused_from"] == "experiment=table3/variant=implicit/seed=0"
    assert manifest["experiment"] == "table2" and json.loads((copy / "spec.json").read_text())["experiment"] == "table2"
    pd.testing.assert_frame_equal(read_run(copy)["evals"], separate[0]["evals"])
    assert run_jobs(shared, store).count("skipped") == 2  # a rerun does nothing
    forced = run_jobs(shared, store, force=True)
    assert sorted(o.status for o in forced.outcomes) == ["done", "reused"]
    source = store.manifest(store.run_dir("table3", "implicit", 0))
    assert store.manifest(copy)["source_finished"] == source["finished"] > manifest["source_finished"]  # recopied
    again = run_jobs(expand(experiments, ["table2"], scale="full", seed=0, variants=["new"]), store, force=True)
    assert again.count("done") == 1  # forced on its own, it trains


def test_a_copy_is_copied_on_when_the_training_it_came_from_is_gone(tmp_path: Path) -> None:
    """table2/new is a copy of table3/implicit; with table3/implicit removed (rerun under another
    spec, say), a third experiment of the same training copies the copy and keeps the training's times."""
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(deep_merge(TINY_FILE, {"experiments": {"again": {"variants": ["new"]}}})))
    experiments = load_experiments(path)
    store = Store(tmp_path / "results")
    pair = expand(experiments, ["table3"], scale="full", seed=0, variants=["implicit"]) + \
        expand(experiments, ["table2"], scale="full", seed=0, variants=["new"])
    assert sorted(o.status for o in run_jobs(pair, store).outcomes) == ["done", "reused"]
    first_copy = store.manifest(store.run_dir("table2", "new", 0))
    shutil.rmtree(store.run_dir("table3", "implicit", 0))
    outcome = run_jobs(expand(experiments, ["again"], scale="full", seed=0), store)
    assert outcome.count("reused") == 1
    second_copy = store.manifest(store.run_dir("again", "new", 0))
    assert second_copy["reused_from"] == "experiment=table2/variant=new/seed=0"
    assert (second_copy["source_started"], second_copy["source_finished"]) == \
        (first_copy["source_started"], first_copy["source_finished"])
    pd.testing.assert_frame_equal(read_run(store.run_dir("again", "new", 0))["evals"],
                                  read_run(store.run_dir("table2", "new", 0))["evals"])


def test_a_run_whose_training_stays_is_relabelled_in_place_not_copied_onto_itself(tiny_file: Path, tmp_path: Path) -> None:
    """A seed count is outside the training key but inside the run id: the stored run becomes
    stale, and the rerun relabels its own folder (new run id, same data, still a training)."""
    store = Store(tmp_path / "results")
    job = expand(load_experiments(tiny_file), ["table3"], scale="full", seed=0, variants=["standard"])
    assert run_jobs(job, store).count("done") == 1
    folder = store.run_dir("table3", "standard", 0)
    before, evals = store.manifest(folder), read_run(folder)["evals"]
    tiny_file.write_text(yaml.safe_dump(deep_merge(TINY_FILE, {"experiments": {"table3": {"overrides": {"seeds": 3}}}})))
    again = expand(load_experiments(tiny_file), ["table3"], scale="full", seed=0, variants=["standard"])
    assert again[0].spec.seeds == 3 and not store.is_done(again[0].spec, 0)
    assert run_jobs(again, store).count("reused") == 1
    after = store.manifest(folder)
    assert after["run_id"] != before["run_id"] and store.is_done(again[0].spec, 0)
    assert "reused_from" not in after and after["wall_s"] == before["wall_s"] and after["finished"] == before["finished"]
    assert json.loads((folder / "spec.json").read_text())["seeds"] == 3
    pd.testing.assert_frame_equal(read_run(folder)["evals"], evals)


def test_jobs_are_seed_major_so_a_partial_protocol_has_every_variant(tiny_file: Path) -> None:
    jobs = expand(load_experiments(tiny_file), ["table3"], scale="full", seeds=3)
    assert [(j.seed, j.spec.variant) for j in jobs] == [
        (0, "standard"), (0, "implicit"), (1, "standard"), (1, "implicit"), (2, "standard"), (2, "implicit")]


def test_report_includes_the_committed_findings_and_renders_each_scale(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", seed=0, variants=["implicit"]),
             Store(results, "smoke"))
    (results / "scales" / "smoke" / "FINDINGS.md").write_text("## Findings\n\nImplicit beats standard `zz-marker`.\n")
    result = CliRunner().invoke(app, ["report", "--experiments", str(tiny_file), "--results", str(results),
                                      "--scale", "smoke", "--no-mlflow"])
    assert result.exit_code == 0, result.output
    text = (results / "scales" / "smoke" / "report" / "REPORT.md").read_text()
    assert "zz-marker" in text and "1 stored runs" in text


def test_report_leaves_out_runs_whose_spec_changed_since_they_ran(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", seed=0), Store(results, "smoke"))
    changed = deep_merge(TINY_FILE, {"variants": {"implicit": {"pretrain": {"method": "implicit", "steps": 5}}}})
    tiny_file.write_text(yaml.safe_dump(changed))
    result = CliRunner().invoke(app, ["report", "--experiments", str(tiny_file), "--results", str(results),
                                      "--scale", "smoke", "--no-mlflow"])
    assert result.exit_code == 0, result.output
    text = (results / "scales" / "smoke" / "report" / "REPORT.md").read_text()
    assert "1 stored runs" in text
    assert "`table3` / `implicit` / seed 0: stale" in text and "/ `standard` / seed 0: stale" not in text


def test_reach_command_stores_one_row_per_setting(tiny_file: Path, tmp_path: Path) -> None:
    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    folder = store.run_folders()[0]
    runner = CliRunner()
    for _ in range(2):
        result = runner.invoke(app, ["criticality", "reach", str(folder), "--samples", "32", "--results", str(store.root)])
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["criticality", "reach", str(folder), "--samples", "32", "--weights", "best",
                                 "--results", str(store.root)])
    assert result.exit_code == 0, result.output
    rows = pd.read_parquet(folder / "reach.parquet")
    assert list(rows["weights"]) == ["final", "best"]
    assert rows["r2_max"].between(0, 1).all()


def test_the_mlp_control_and_a_sensitivity_experiment_run_and_report(tiny_file: Path, tmp_path: Path) -> None:
    """The mlp row trains without pre-training (no cache entry, no lattice table); a sensitivity
    experiment's report says which setting each row changes from its baseline."""
    mlp = {"nca": {"network": "mlp"}, "pretrain": {"method": "none"}}
    spec_file = deep_merge(TINY_FILE, {
        "variants": {"mlp": mlp, "mlp-gamma": deep_merge(mlp, {"ddqn": {"gamma": 0.5}}),
                     "implicit-batch": {"pretrain": {"method": "implicit"}, "ddqn": {"batch": 6}}},
        "experiments": {"sens": {"table": "ours", "variants": ["mlp", "mlp-gamma", "implicit", "implicit-batch"],
                                 "baselines": ["mlp", "implicit"], "overrides": {"control": "ddqn"}}}})
    tiny_file.write_text(yaml.safe_dump(spec_file))
    results = tmp_path / "results"
    store = Store(results, "smoke")
    summary = run_jobs(expand(load_experiments(tiny_file), ["sens"], scale="smoke"), store)
    assert summary.count("done") == 4 and not summary.failed
    mlp_run = store.run_dir("sens", "mlp", 0)
    assert read_run(mlp_run)["manifest"]["summary"]["arch"] == "mlp"
    assert not (mlp_run / "lattice.parquet").exists()
    assert len(list((results / "cache" / "pretrain").iterdir())) == 1  # implicit's, shared by both its rows
    result = CliRunner().invoke(app, ["report", "--experiments", str(tiny_file), "--results", str(results),
                                      "--scale", "smoke", "--no-mlflow"])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(results / "scales" / "smoke" / "report" / "tables" / "table_sens.csv")
    rows = table.set_index("variant")
    assert rows.loc["mlp-gamma", "setting"] == "ddqn.gamma" and float(rows.loc["mlp-gamma", "value"]) == 0.5
    assert rows.loc["implicit-batch", "baseline"] == "implicit" and rows.loc["implicit-batch", "setting"] == "ddqn.batch"
    assert rows.loc["mlp", "setting"] == "(baseline)"
    assert not any(c.startswith("paper") for c in table.columns)


def test_device_cuda_without_a_gpu_exits_2_before_any_work(tiny_file: Path, tmp_path: Path) -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    result = CliRunner().invoke(app, ["train", "table3", "--device", "cuda", "--experiments", str(tiny_file),
                                      "--results", str(tmp_path / "results")])
    assert result.exit_code == 2, result.output
    assert "no CUDA GPU" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "results" / "runs").exists()
