"""A CLI people enjoy using (issue 24): report picks its scale, evaluate scores both weights, --version, -h, help lists experiments, no third-party noise."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from ncactl.cli import app
from ncactl.protocol import expand, run_jobs
from ncactl.specs import load_experiments
from ncactl.store import CODE_VERSION, Store
from tests.test_protocol import TINY_FILE


@pytest.fixture
def tiny_file(tmp_path: Path) -> Path:
    path = tmp_path / "experiments.yaml"
    path.write_text(yaml.safe_dump(TINY_FILE))
    return path


def report(tiny_file: Path, results: Path, *args: str):
    return CliRunner().invoke(app, ["report", "--experiments", str(tiny_file), "--results", str(results),
                                    "--no-mlflow", *args])


def test_a_store_with_only_smoke_runs_is_reported_at_smoke_without_asking(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    result = report(tiny_file, results)
    assert result.exit_code == 0, result.output
    assert "reporting scale smoke" in result.output
    text = (results / "scales" / "smoke" / "report" / "REPORT.md").read_text()
    assert "from 2 stored runs" in text
    assert not (results / "report").exists()  # one rule: a scale's report sits beside its run tree


def test_several_other_scales_with_runs_exit_2_naming_them(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    shutil.copytree(results / "scales" / "smoke", results / "scales" / "long")
    result = report(tiny_file, results)
    assert result.exit_code == 2, result.output
    assert "smoke (2 runs)" in result.output and "long (2 runs)" in result.output and "--scale" in result.output
    asked = report(tiny_file, results, "--scale", "full")
    assert asked.exit_code == 2 and "no runs at scale full" in asked.output, asked.output


@pytest.mark.parametrize("make", [lambda p: p.mkdir(), lambda p: None], ids=["empty", "missing"])
def test_an_empty_or_missing_results_directory_exits_2_unless_allowed(tiny_file: Path, tmp_path: Path, make) -> None:
    results = tmp_path / "results"
    make(results)
    result = report(tiny_file, results)
    assert result.exit_code == 2, result.output
    assert "no runs" in result.output or "no results directory" in result.output, result.output
    if results.is_dir():
        allowed = report(tiny_file, results, "--allow-empty")
        assert allowed.exit_code == 0 and (results / "report" / "REPORT.md").is_file(), allowed.output


def test_version_and_short_help() -> None:
    version = CliRunner().invoke(app, ["--version"])
    assert version.exit_code == 0 and CODE_VERSION in version.output and version.output.startswith("ncactl ")
    for args in (["-h"], ["report", "-h"], ["criticality", "-h"]):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0 and "Usage" in result.output, args


def test_evaluate_stores_and_shows_final_and_best_weights_by_default(tiny_file: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    folder = store.run_folders()[0]
    args = ["evaluate", str(folder), "--episodes", "2", "--max-steps", "20", "--eval-seed", "5", "--results", str(store.root)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "final" in result.output and "best" in result.output and "eval seed 5" in result.output
    rows = pq.read_table(folder / "robustness.parquet").to_pandas()
    assert sorted(rows.groupby("weights").size().items()) == [("best", 2), ("final", 2)]
    assert set(rows["eval_seed"]) == {5}
    only = CliRunner().invoke(app, [*args[:-2], "--weights", "final", "--results", str(store.root)])
    assert only.exit_code == 0 and "already stored" in only.output and "best" not in only.output.split("eval seed 5")[1]


def test_train_help_lists_the_experiments() -> None:
    result = CliRunner().invoke(app, ["train", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0
    assert all(name in result.output for name in ("pretraining", "table3", "lunarlander")), result.output


def test_a_gif_is_written_without_sdl_noise_on_the_terminal(tiny_file: Path, tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    store = Store(tmp_path / "results", "smoke")
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke", variants=["implicit"]), store)
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER")}
    gif = tmp_path / "episode.gif"
    done = subprocess.run([sys.executable, "-m", "ncactl.cli", "evaluate", str(store.run_folders()[0]), "--weights",
                           "final", "--episodes", "1", "--max-steps", "5", "--gif", str(gif), "--results", str(store.root)],
                          capture_output=True, text=True, env={**env, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert done.returncode == 0, done.stderr
    assert gif.is_file() and "XDG_RUNTIME_DIR" not in done.stderr + done.stdout, done.stderr


@pytest.mark.parametrize("command", [["pretrain"], ["train"], ["ablate"], ["evaluate"], ["report"], ["sync"],
                                     ["criticality", "ising"], ["criticality", "reach"]], ids=" ".join)
def test_every_command_help_shows_an_example(command: list[str]) -> None:
    result = CliRunner().invoke(app, [*command, "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0 and "Example" in result.output and "ncactl " in result.output, result.output


@pytest.mark.parametrize("command", [["train"], ["report"], ["sync"], ["evaluate"]], ids=" ".join)
def test_help_shows_no_type_on_flags_and_keeps_every_placeholder(command: list[str]) -> None:
    result = CliRunner().invoke(app, [*command, "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0, result.output
    assert "<bool>" not in result.output
    assert "sqlite:////" not in result.output  # a <placeholder> swallowed by the markdown renderer
    assert "--help" in result.output


def test_a_help_paragraph_is_reflowed_not_broken_where_the_docstring_wraps() -> None:
    result = CliRunner().invoke(app, ["train", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert "jobs stored as failed run again unless" in " ".join(result.output.split()), result.output


def test_report_mirror_switch_has_the_train_commands_name_and_keeps_its_old_one(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    for switch in ("--no-mlflow", "--no-sync-mlflow"):
        result = CliRunner().invoke(app, ["report", "--experiments", str(tiny_file), "--results", str(results), switch])
        assert result.exit_code == 0, result.output
    assert not (results / "mlflow.db").exists()


def test_sync_mirrors_only_the_scale_asked_for_and_rejects_one_without_runs(tiny_file: Path, tmp_path: Path) -> None:
    import mlflow

    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    bogus = CliRunner().invoke(app, ["sync", "--results", str(results), "--scale", "long"])
    assert bogus.exit_code == 2 and "scales with runs: smoke" in bogus.output, bogus.output
    done = CliRunner().invoke(app, ["sync", "--results", str(results), "--scale", "smoke"])
    assert done.exit_code == 0 and done.output.startswith("2 runs mirrored"), done.output
    mlflow.set_tracking_uri(f"sqlite:///{results / 'mlflow.db'}")
    runs = mlflow.search_runs(search_all_experiments=True)
    assert len(runs) == 2 and set(runs["tags.scale"]) == {"smoke"}


def test_off_a_terminal_a_long_job_prints_plain_progress_lines_and_quiet_prints_none(tiny_file: Path, tmp_path: Path) -> None:
    args = ["train", "table3", "--experiments", str(tiny_file), "--scale", "smoke", "--seed", "0",
            "--variant", "implicit", "--no-mlflow"]
    result = CliRunner().invoke(app, [*args, "--results", str(tmp_path / "a")])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if "current job:" in line]
    assert len(lines) >= 2 and any("(100%)" in line for line in lines), result.output
    assert len(lines) <= 2 * 11 + 2  # a tenth of each stage at most (pre-training, training)
    quiet = CliRunner().invoke(app, [*args, "--results", str(tmp_path / "b"), "--quiet"])
    assert quiet.exit_code == 0 and "current job:" not in quiet.output, quiet.output


def test_report_copies_the_claims_table_into_the_readme_block_and_refuses_a_file_without_one(
        tiny_file: Path, tmp_path: Path) -> None:
    from ncactl.commands.report import copy_claims
    from ncactl.store import StoreError

    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    assert report(tiny_file, results).exit_code == 0
    folder = results / "scales" / "smoke" / "report"
    readme = tmp_path / "README.md"
    readme.write_text("# title\n\n<!-- claims:begin -->\nold table\n<!-- claims:end -->\n\nafter\n")
    copy_claims(folder, readme)
    table = (folder / "tables" / "claims.md").read_text().strip()
    assert readme.read_text() == f"# title\n\n<!-- claims:begin -->\n{table}\n<!-- claims:end -->\n\nafter\n"
    plain = tmp_path / "plain.md"
    plain.write_text("no block here\n")
    with pytest.raises(StoreError, match="claims:begin"):
        copy_claims(folder, plain)
    assert plain.read_text() == "no block here\n"


def test_report_copies_into_the_readme_only_the_full_scales_claims(tiny_file: Path, tmp_path: Path) -> None:
    results = tmp_path / "results"
    run_jobs(expand(load_experiments(tiny_file), ["table3"], scale="smoke"), Store(results, "smoke"))
    readme = tmp_path / "README.md"
    readme.write_text("<!-- claims:begin -->\nthe full table\n<!-- claims:end -->\n")
    refused = report(tiny_file, results, "--readme", str(readme))
    assert refused.exit_code == 2 and "scale full" in refused.output, refused.output
    assert readme.read_text() == "<!-- claims:begin -->\nthe full table\n<!-- claims:end -->\n"
