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

import pytest

from ncactl.specs import SpecError, load_experiments
from ncactl.store import CODE_VERSION, run_id

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = sorted((ROOT / "results").glob("**/runs/experiment=*/variant=*/seed=*/manifest.json"))


def current_manifests() -> list[dict]:
    manifests = [json.loads(path.read_text()) for path in MANIFESTS]
    return [m for m in manifests if m.get("code_version") == CODE_VERSION]


@pytest.mark.skipif(not MANIFESTS or not (ROOT / "experiments.yaml").is_file(), reason="no committed store here")
def test_every_current_run_matches_its_resolved_spec() -> None:
    experiments = load_experiments(ROOT / "experiments.yaml")
    stale = []
    for manifest in current_manifests():
        where = f"{manifest['experiment']}/{manifest['variant']}/seed {manifest['seed']} ({manifest['scale']})"
        try:
            spec = experiments.resolve(manifest["experiment"], manifest["variant"], manifest["scale"])
        except SpecError:
            stale.append(f"{where}: no longer in experiments.yaml")
            continue
        if run_id(spec, int(manifest["seed"])) != manifest["run_id"]:
            stale.append(f"{where}: its spec changed")
    assert not stale, "stored runs made stale by experiments.yaml:\n" + "\n".join(stale)
