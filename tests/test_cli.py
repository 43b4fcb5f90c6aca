"""The CLI's wiring (ncactl.cli): options reach run_protocol as one ProtocolOptions, ablate's switches
pick the variant, and ablate, sync and criticality ising run end to end on tiny inputs."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from ncactl import cli, protocol
from ncactl.options import Backend, Device, ProtocolOptions
from ncactl.protocol import ProtocolSummary
from ncactl.store import Store
from tests.test_protocol import TINY_FILE


@pytest.fixture
def tiny_file(tmp_path: Path) -> Path:
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    return path


@pytest.fixture
def captured(monkeypatch) -> list[tuple]:
    """Calls of protocol.run_protocol (none runs) and of the MLflow mirror."""
    calls: list[tuple] = []

    def fake(experiments, names, options, stage=None, **callbacks):
        calls.append((Path(experiments), names, options, stage))
        return ProtocolSummary()

    monkeypatch.setattr(protocol, "run_protocol", fake)
    monkeypatch.setattr(cli, "mirror", lambda store, uri, quiet=False: calls.append(("mirror", store.root, uri)) or 0)
    return calls


def test_protocol_defaults_are_the_options_defaults(captured) -> None:
    result = CliRunner().invoke(cli.app, ["train", "table3"])
    assert result.exit_code == 0, result.output
    assert captured[0] == (Path("experiments.yaml"), ["table3"], ProtocolOptions(), None)
    assert captured[1] == ("mirror", Path("results"), None)  # mirrored after the jobs by default


def test_every_shared_option_reaches_the_options_object(captured, tmp_path: Path) -> None:
    args = ["pretrain", "pretraining", "--seeds", "3", "--scale", "smoke", "--experiments", str(tmp_path / "e.yaml"),
            "--results", str(tmp_path / "r"), "--workers", "2", "--backend", "ray", "--ray-address", "auto",
            "--force", "--quiet", "--mlflow-uri", "sqlite:///m.db", "--no-mlflow", "--variant", "a", "--variant", "b",
            "--skip-failed", "--device", "cpu"]
    result = CliRunner().invoke(cli.app, args)
    assert result.exit_code == 0, result.output
    assert captured == [(tmp_path / "e.yaml", ["pretraining"], ProtocolOptions(
        results=tmp_path / "r", scale="smoke", seeds=3, variants=("a", "b"), workers=2, backend=Backend.ray,
        ray_address="auto", device=Device.cpu, force=True, skip_failed=True, quiet=True, mirror=False,
        mlflow_uri="sqlite:///m.db"), "pretrain")]


@pytest.mark.parametrize("switches, variants", [
    ([], None), (["--no-pre-process"], ("new-no-pre-process",)), (["--no-post-process"], ("new-no-post-process",)),
    (["--no-pre-process", "--no-post-process"], ("old",))], ids=["all", "no-pre", "no-post", "old"])
def test_ablate_switches_pick_the_table2_variant(captured, switches: list[str], variants) -> None:
    result = CliRunner().invoke(cli.app, ["ablate", *switches, "--seed", "4", "--no-mlflow"])
    assert result.exit_code == 0, result.output
    (_, names, options, stage), = captured
    assert names == ["table2"] and options.variants == variants and options.seed == 4 and stage is None


def test_seeds_and_seed_together_exit_2_before_anything_runs(captured) -> None:
    for command in (["train", "table3"], ["pretrain", "table3"], ["ablate"]):
        result = CliRunner().invoke(cli.app, [*command, "--seeds", "2", "--seed", "1"])
        assert result.exit_code == 2 and "give --seeds or --seed, not both" in result.output, result.output
    assert captured == []


def test_a_failed_job_exits_1_and_is_listed(monkeypatch) -> None:
    summary = ProtocolSummary([protocol.Outcome("t/v/seed=0", "failed", "TrainingDiverged: boom")])
    monkeypatch.setattr(protocol, "run_protocol", lambda *args, **kwargs: summary)
    result = CliRunner().invoke(cli.app, ["train", "table3", "--no-mlflow"])
    assert result.exit_code == 1 and "1 failed" in result.output and "TrainingDiverged: boom" in result.output


def test_ablate_runs_the_chosen_variant_only(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "r"
    result = CliRunner().invoke(cli.app, ["ablate", "--no-post-process", "--experiments", str(tiny_file), "--results",
                                          str(results), "--scale", "smoke", "--no-mlflow", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "table2@smoke: 1 done" in result.output
    folders = Store(results, "smoke").run_folders()
    assert [(f.parent.parent.name, f.parent.name) for f in folders] == [("experiment=table2", "variant=new-no-post-process")]


def test_sync_mirrors_what_is_stored_once(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "r"
    protocol.run_protocol(tiny_file, ["table3"], ProtocolOptions(results=results, seed=0, variants=("implicit",)))
    first = CliRunner().invoke(cli.app, ["sync", "--results", str(results)])
    assert first.exit_code == 0 and "1 runs mirrored" in first.output, first.output
    assert (results / "mlflow.db").is_file()
    again = CliRunner().invoke(cli.app, ["sync", "--results", str(results)])
    assert again.exit_code == 0 and "0 runs mirrored" in again.output, again.output
    missing = CliRunner().invoke(cli.app, ["sync", "--results", str(tmp_path / "nope")])
    assert missing.exit_code == 2 and "no results directory" in missing.output


def test_criticality_ising_stores_the_scan_and_renders_both_figures(tmp_path: Path) -> None:
    results = tmp_path / "r"
    result = CliRunner().invoke(cli.app, ["criticality", "ising", "--size", "8", "--temperatures", "2.0,3.0",
                                          "--equilibration", "0", "--record", "10", "--replicas", "2",
                                          "--results", str(results)])
    assert result.exit_code == 0, result.output
    assert "L = 8: xi peaks at T = " in result.output
    scan = pd.read_parquet(results / "ising" / "scan.parquet")
    assert sorted(set(scan["temperature"])) == [2.0, 3.0] and len(scan) == 4  # 2 temperatures x 2 replicas
    assert (results / "ising" / "profiles.parquet").is_file()
    figures = sorted(p.name for p in (results / "report" / "figures").iterdir())
    assert figures == ["ising_correlation_profiles.png", "ising_xi_vs_temperature.png"]
    bad = CliRunner().invoke(cli.app, ["criticality", "ising", "--temperatures", "2.0,warm", "--results", str(results)])
    assert bad.exit_code == 2 and "comma-separated numbers" in bad.output
