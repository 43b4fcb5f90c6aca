"""The committed store agrees with experiments.yaml: every run folder of the current code version
is the run its experiment, variant, seed and scale resolve to now.

A run's id hashes its whole resolved spec, so an edit of experiments.yaml (a new default, a moved
anchor) silently turns stored runs stale, and the report then leaves them out. This test makes such
an edit deliberate: either it keeps the stored ids (the ES and pre-training experiments pin the DDQN
block they do not use, the sensitivity screen pins its reference loop), or the same change replaces
the runs it invalidates.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from ncactl.commands.report import stale_runs
from ncactl.specs import load_experiments
from ncactl.store import CODE_VERSION

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = sorted((ROOT / "results").glob("**/runs/experiment=*/variant=*/seed=*/manifest.json"))


def current_runs() -> dict[str, pd.DataFrame]:
    """Scale -> the (experiment, variant, seed, run_id) of its committed runs of the current code version."""
    manifests = [json.loads(path.read_text()) for path in MANIFESTS]
    frame = pd.DataFrame([{key: m[key] for key in ("scale", "experiment", "variant", "seed", "run_id")}
                          for m in manifests if m.get("code_version") == CODE_VERSION])
    return {scale: rows.drop(columns="scale") for scale, rows in frame.groupby("scale")} if len(frame) else {}


@pytest.mark.skipif(not MANIFESTS or not (ROOT / "experiments.yaml").is_file(), reason="no committed store here")
def test_every_current_run_matches_its_resolved_spec() -> None:
    experiments = load_experiments(ROOT / "experiments.yaml")
    stale = [line for scale, frame in current_runs().items() for line in stale_runs(frame, experiments, scale)[1]]
    assert not stale, "stored runs made stale by experiments.yaml:\n" + "\n".join(stale)


@pytest.mark.skipif(not MANIFESTS or not (ROOT / "experiments.yaml").is_file(), reason="no committed store here")
@pytest.mark.parametrize("scale", ["full", "long"])
def test_the_committed_report_is_what_the_committed_store_renders(scale: str, tmp_path: Path, monkeypatch) -> None:
    """REPORT.md and every table, rendered afresh from the committed runs, equal the committed files byte
    for byte (figures are left out: their bytes follow matplotlib's version). Fails when runs were committed
    without re-rendering the report (``ncactl report``, ``--scale long``)."""
    from ncactl.commands.report import build_report
    from ncactl.store import Store

    monkeypatch.chdir(ROOT)  # the report names the store by the path it was given, relative here as the CLI's
    store = Store(Path("results"), scale)
    committed = store.report_folder()
    if not committed.is_dir():
        pytest.skip(f"no committed report at scale {scale}")
    build_report(store, load_experiments("experiments.yaml"), tmp_path, scale)
    fresh_tables = sorted(p.name for p in (tmp_path / "tables").iterdir())
    assert fresh_tables == sorted(p.name for p in (committed / "tables").iterdir())
    rendered = {p.name for p in (tmp_path / "figures").iterdir()}  # names only: the bytes follow matplotlib
    assert rendered == {p.name for p in (committed / "figures").iterdir()}, "stale or missing figures: rerun `ncactl report`"
    for name in ["REPORT.md", *(f"tables/{t}" for t in fresh_tables)]:
        assert (tmp_path / name).read_bytes() == (committed / name).read_bytes(), f"{name}: rerun `ncactl report`"
