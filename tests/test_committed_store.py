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
