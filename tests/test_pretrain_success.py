"""The success test of a pre-training and the success gating (docs/method.md section 3)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
import yaml

from ncactl import pretrain_success
from ncactl.nca import build_nca
from ncactl.pretrain_success import judge, measure, record_measures
from ncactl.protocol import Job, PretrainingFailed, gate
from ncactl.report.claims import GATE_FAILURE
from ncactl.seeding import attempt_seed
from ncactl.specs import deep_merge
from ncactl.store import Store, pretrain_key, run_id
from tests.test_protocol import TINY_FILE, run_ncactl

PASSING = {"xi": 2.0, "decay": 0.4, "variance": 0.01, "reach": 0.9}


def smooth_noise(t: int = 32, c: int = 4, size: int = 8, seed: int = 0) -> torch.Tensor:
    """[T, C, H, W] white noise blurred twice by a circular 3x3 box: short-ranged, decaying C(r)."""
    x = torch.randn(t * c, 1, size, size, generator=torch.Generator().manual_seed(seed))
    for _ in range(2):
        x = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="circular"), 3, stride=1)
    return x.reshape(t, c, size, size)


# ---------------------------------------------------------------------- the criteria

def test_the_criteria_pass_within_their_thresholds_and_fail_outside(make_spec) -> None:
    spec = make_spec({"nca": {"height": 8, "width": 8}})
    assert judge(PASSING, spec).succeeded
    for name, value, failed in [("xi", 0.0, "no correlation"), ("xi", 1000.0, "the fit's cap: flat"),
                                ("xi", 4.1, "beyond L/2"), ("xi", math.nan, "not finite"),
                                ("decay", 0.01, "flat"), ("decay", -0.1, "rising"),
                                ("variance", 0.0, "dead"), ("reach", 0.02, "blind")]:
        test = judge({**PASSING, name: value}, spec)
        assert not test.succeeded and not test.passed[name], failed
        assert [k for k, ok in test.passed.items() if not ok] == [name]
        assert test.failures().startswith(name)
    assert judge({**PASSING, "xi": 4.0}, spec).succeeded  # L/2 itself is inside


def test_a_short_ranged_moving_record_passes_decay_and_variance(make_spec) -> None:
    values = record_measures(smooth_noise(), make_spec().pretrain, info_channels=4)
    passed = judge({**PASSING, **values, "xi": 2.0}, make_spec({"nca": {"height": 8, "width": 8}})).passed
    assert passed["decay"] and passed["variance"], values


@pytest.mark.parametrize("remove_spatial_mean", [True, False])
def test_a_synchronously_oscillating_lattice_fails(make_spec, remove_spatial_mean: bool) -> None:
    spec = make_spec({"nca": {"height": 8, "width": 8}, "pretrain": {"remove_spatial_mean": remove_spatial_mean}})
    wave = torch.sin(torch.arange(32.0) * math.pi / 4)[:, None, None, None]  # every site in phase
    frames = wave * torch.ones(32, 4, 8, 8) + 0.1 * torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    values = record_measures(frames, spec.pretrain, info_channels=4)
    test = judge({**PASSING, **values}, spec)
    assert not test.passed["decay"] and not test.passed["xi"], values  # C(r) all 0 (mean removed) or all 1
    assert test.passed["variance"]  # it moves: only the flat C(r) catches it


def test_a_frozen_lattice_fails(make_spec) -> None:
    spec = make_spec({"nca": {"height": 8, "width": 8}})
    frames = smooth_noise(t=1).expand(32, -1, -1, -1).contiguous()  # one random pattern, held
    values = record_measures(frames, spec.pretrain, info_channels=4)
    test = judge({**PASSING, **values}, spec)
    assert not test.passed["variance"] and not test.passed["decay"] and not test.passed["xi"], values


def test_an_nca_whose_update_is_zero_is_dead_and_blind(tiny_spec) -> None:
    nca = build_nca(tiny_spec, 0)  # a fresh NCA: update_w = 0, only the clamped input cells move
    assert float(nca.params["update_w"].detach().abs().max()) == 0.0
    test = judge(measure(nca.stacked(), nca, tiny_spec.pretrain, 0), tiny_spec)
    assert not test.passed["variance"] and not test.passed["reach"] and not test.succeeded, test.values


def test_an_nca_whose_outputs_ignore_the_inputs_is_blind(tiny_spec) -> None:
    nca = build_nca(tiny_spec, 0)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        nca.params["update_w"].copy_(0.3 * torch.randn(nca.params["update_w"].shape, generator=generator))
        nca.params["pre_w3"].zero_()  # the pre-process writes 0 whatever the observation
        nca.params["pre_b3"].zero_()
    test = judge(measure(nca.stacked(), nca, tiny_spec.pretrain, 0), tiny_spec)
    assert not test.passed["reach"] and not test.succeeded, test.values
    assert test.values["reach"] < 0.1


def test_measuring_leaves_the_weights_unchanged(tiny_spec) -> None:
    nca = build_nca(tiny_spec, 0)
    before = {k: v.clone() for k, v in nca.params.items()}
    first = measure(nca.stacked(), nca, tiny_spec.pretrain, 0)
    assert all(torch.equal(before[k], v) for k, v in nca.params.items())
    assert measure(nca.stacked(), nca, tiny_spec.pretrain, 0) == first  # a fixed protocol per seed


# ---------------------------------------------------------------------- gating

def test_attempt_seeds_are_deterministic_distinct_and_attempt_0_is_the_run_seed() -> None:
    assert attempt_seed(3, 0) == 3
    assert attempt_seed(3, 1) == attempt_seed(3, 1) != attempt_seed(3, 2)
    seeds = {attempt_seed(s, k) for s in range(10) for k in range(1, 5)}
    assert len(seeds) == 40 and min(seeds) >= 2**40


def test_gating_fields_leave_cache_keys_alone_and_change_only_gated_run_ids(make_spec) -> None:
    explicit = make_spec({"pretrain": {"method": "explicit"}})
    assert explicit.pretrain.gated and not make_spec({"pretrain": {"method": "implicit"}}).pretrain.gated
    other = make_spec({"pretrain": {"method": "explicit", "attempts": 7, "success_min_reach": 0.9}})
    assert pretrain_key(other, 0) == pretrain_key(explicit, 0)  # the weights do not depend on them
    ungated = make_spec({"pretrain": {"method": "explicit", "gate_methods": []}})
    assert run_id(ungated, 0) != run_id(explicit, 0)  # a gated run is another run


@pytest.fixture
def gated_job(make_spec) -> Job:
    return Job(make_spec({"pretrain": {"method": "explicit", "attempts": 3}}), seed=0)


def test_gating_takes_the_first_passing_attempt_the_same_for_the_same_seed(gated_job, tmp_path, monkeypatch) -> None:
    real_judge = pretrain_success.judge
    monkeypatch.setattr(pretrain_success, "judge", lambda values, spec: pretrain_success.SuccessTest(
        values, {name: False for name in values}))
    store = Store(tmp_path / "a")
    with pytest.raises(PretrainingFailed) as failed:
        gate(gated_job, store, lambda step, total: None)
    assert failed.value.info["attempts"] == 3 and not failed.value.info["succeeded"]
    assert len(list(store.cache.iterdir())) == 3  # every attempt is kept
    second = json.loads((store.cache / pretrain_key(gated_job.spec, attempt_seed(0, 1)) / "info.json").read_text())
    assert second["seed"] == attempt_seed(0, 1)

    def passes_attempt_1(values, spec):  # pass exactly the measures of attempt 1
        test = real_judge(values, spec)
        return pretrain_success.SuccessTest(values, {name: values == second["measures"] for name in test.passed})

    monkeypatch.setattr(pretrain_success, "judge", passes_attempt_1)
    cached, info = gate(gated_job, store, lambda step, total: None)
    assert (info["attempt"], info["attempts"], info["succeeded"]) == (1, 2, True)
    assert cached.name == pretrain_key(gated_job.spec, attempt_seed(0, 1))
    assert len(list(store.cache.iterdir())) == 3  # from the cache: nothing recomputed
    fresh = Store(tmp_path / "b")
    again, info_again = gate(gated_job, fresh, lambda step, total: None)  # recomputed from nothing
    assert again.name == cached.name and info_again["attempt"] == 1
    assert len(list(fresh.cache.iterdir())) == 2  # attempt 2 never ran


def test_an_ungated_method_takes_attempt_0_whether_or_not_it_passed(make_spec, tmp_path) -> None:
    job = Job(make_spec({"pretrain": {"method": "explicit", "gate_methods": [], "success_min_reach": 1.0}}), seed=0)
    cached, info = gate(job, Store(tmp_path), lambda step, total: None)
    assert (info["attempt"], info["attempts"], info["succeeded"]) == (0, 1, False)
    assert cached.name == pretrain_key(job.spec, 0)


def test_a_failed_gate_stores_a_failed_run_with_its_reason_and_exits_1(tmp_path: Path) -> None:
    spec_file = tmp_path / "experiments.yaml"
    spec_file.write_text(yaml.safe_dump(deep_merge(TINY_FILE, {
        "defaults": {"pretrain": {"gate_methods": ["explicit"], "attempts": 2, "success_min_reach": 1.0}},
        "experiments": {"gated": {"variants": ["explicit"], "overrides": {"seeds": 1, "control": "ddqn"}}},
    })))
    results = tmp_path / "results"
    proc = run_ncactl("train", "gated", "--experiments", str(spec_file), "--results", str(results),
                      "--no-mlflow", "--quiet")
    assert proc.returncode == 1, proc.stderr
    assert "no pre-training attempt of 2 passed" in " ".join(proc.stderr.split())  # Rich wraps lines
    store = Store(results)
    [folder] = store.run_folders()
    manifest = store.manifest(folder)
    assert manifest["status"] == "failed" and manifest["reason"].startswith(GATE_FAILURE)  # as the claims table reads it
    assert "reach" in manifest["reason"]
    summary = manifest["summary"]
    assert summary["pretrain_attempts"] == 2 and summary["pretrain_succeeded"] is False
    assert summary["pretrain_reach_ok"] is False and summary["pretrain_attempt"] == 1
    assert len(list(store.cache.iterdir())) == 2



def test_a_gated_pretraining_experiment_stores_its_failure_as_a_done_measurement(make_spec, tmp_path) -> None:
    from ncactl.protocol import execute

    spec = make_spec({"stage": "pretrain", "pretrain": {"method": "explicit", "attempts": 2, "success_min_reach": 1.0}})
    store = Store(tmp_path)
    assert execute(Job(spec, seed=0), store).status == "done"
    [folder] = store.run_folders()
    summary = store.manifest(folder)["summary"]
    assert (summary["pretrain_attempts"], summary["pretrain_attempt"], summary["pretrain_succeeded"]) == (2, 1, False)
    assert set(summary) >= {"pretrain_decay", "pretrain_variance", "pretrain_reach", "pretrain_xi_ok"}


def test_an_implicit_start_runs_the_implicit_stage_first_under_the_implicit_key(make_spec, tmp_path) -> None:
    from ncactl.protocol import ensure_pretrained

    spec = make_spec({"pretrain": {"method": "explicit-target", "start": "implicit", "start_steps": 3, "steps": 0}})
    implicit = make_spec({"pretrain": {"method": "implicit", "steps": 3}})
    store = Store(tmp_path)
    cached = ensure_pretrained(Job(spec, seed=0), store, lambda step, total: None)
    stage = store.cache / pretrain_key(implicit, 0)
    assert stage.is_dir() and cached != stage  # the implicit stage is the implicit variant's own entry
    start, result = (torch.load(folder / "weights.pt", weights_only=True) for folder in (stage, cached))
    assert all(torch.equal(start[k], result[k]) for k in start)  # 0 explicit steps: the start itself
    fresh = build_nca(spec, 0).snapshot()
    assert not all(torch.equal(start[k], fresh[k]) for k in start)
    ensure_pretrained(Job(spec, seed=0), store, lambda step, total: None, attempt=1)
    assert (store.cache / pretrain_key(implicit, attempt_seed(0, 1))).is_dir()  # an attempt redraws both stages


def test_a_start_belongs_to_the_explicit_methods(make_spec) -> None:
    with pytest.raises(ValueError, match="start applies to the explicit methods only"):
        make_spec({"pretrain": {"method": "implicit", "start": "implicit"}})
    assert make_spec({"pretrain": {"method": "explicit", "start": "implicit"}}).pretrain.start_stage().method == "implicit"
