"""The first reproduction's verdicts (issue 27): read from git history, frozen in the store, shown in the report."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from ncactl.commands import first_reproduction as fr
from ncactl.store import Store

ROOT = Path(__file__).resolve().parent.parent


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, check=True, text=True).stdout.strip()


def manifest(experiment: str, variant: str, seed: int, version: str, score: float) -> dict:
    return {"experiment": experiment, "variant": variant, "seed": seed, "status": "done", "code_version": version,
            "summary": {"mean_score": score, "max_score": score, "success": False, "env": "CartPole-v1"}}


def test_manifests_are_read_at_the_commit_and_filtered_by_code_version(tmp_path: Path) -> None:
    git(tmp_path, "init", "-q")
    runs = tmp_path / "results" / "runs"
    for k, (version, score) in enumerate([("0.2.0", 40.0), ("0.2.0", 50.0), ("0.4.0", 900.0)]):
        folder = runs / "experiment=table1" / "variant=new" / f"seed={k}"
        folder.mkdir(parents=True)
        (folder / "manifest.json").write_text(json.dumps(manifest("table1", "new", k, version, score)))
    git(tmp_path, "add", "-A")
    git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "runs")
    commit = git(tmp_path, "rev-parse", "HEAD")
    (runs / "experiment=table1" / "variant=new" / "seed=0" / "manifest.json").unlink()  # not in the commit's view
    manifests = fr.manifests_at(tmp_path, commit)
    assert sorted(m["seed"] for m in manifests) == [0, 1, 2]
    frame = fr.summaries_of(manifests, "0.2.0")
    assert frame["mean_score"].tolist() == [40.0, 50.0]
    with pytest.raises(ValueError, match="no run of CODE_VERSION 0.1.0"):
        fr.first_claims(tmp_path, commit, "0.1.0")  # nothing to freeze: refused, not ten "not run" rows


def test_the_committed_first_reproduction_is_what_the_rules_give_on_its_commit() -> None:
    try:
        git(ROOT, "cat-file", "-e", f"{fr.FIRST_COMMIT}^{{commit}}")
    except (subprocess.CalledProcessError, FileNotFoundError):
        pytest.skip("the first reproduction's commit is not in this clone's history")
    committed = Store(ROOT / "results").first_reproduction_claims()
    fresh = fr.first_claims(ROOT)
    pd.testing.assert_frame_equal(committed, fresh, check_dtype=False)
    assert int(committed["runs"].iloc[0]) == 179


def test_the_readme_shows_the_reports_claims_table() -> None:
    from ncactl.report.splice import block

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    table = (ROOT / "results" / "report" / "tables" / "claims.md").read_text(encoding="utf-8").strip()
    assert block(readme, "claims") == table, "rerun `make report` (ncactl report --readme README.md)"
    assert readme.index("<!-- claims:begin -->") < readme.index("## Performance")  # on its first page


@pytest.mark.parametrize("text", [
    "no markers\n",
    "<!-- claims:end -->\n<!-- claims:begin -->\n",
    "<!-- claims:begin -->\na\n<!-- claims:begin -->\n<!-- claims:end -->\n",
    "prose quoting <!-- claims:begin --> and <!-- claims:end --> inline\n",
], ids=["missing", "reversed", "duplicated", "quoted"])
def test_a_block_needs_one_begin_line_then_one_end_line(tmp_path: Path, text: str) -> None:
    from ncactl.report.splice import splice

    path = tmp_path / "README.md"
    path.write_text(text)
    with pytest.raises(ValueError, match="no single"):
        splice(path, "claims", "table")
    assert path.read_text() == text
