"""Tests for ncactl.pretrain (docs/method.md section 3), over the architecture x method family."""

from __future__ import annotations

import math

import pytest
import torch

from ncactl import pretrain as pretrain_module
from ncactl import records
from ncactl.nca import build_nca, flat_index, read_outputs
from ncactl.pool import random_lattices
from ncactl.pretrain import (
    POST_PROCESS_PARAMS,
    explicit_loss,
    mean_target_loss,
    measure_xi,
    pretrain,
    random_positions,
    xi_record,
)


def logged(spec, seed: int = 0):
    """Run pre-training, returning (result, [(step, values), ...])."""
    calls: list[tuple[int, dict]] = []
    result = pretrain(spec, seed, log=lambda step, values: calls.append((step, dict(values))))
    return result, calls


def steps_with(calls, key: str) -> list[int]:
    return [step for step, values in calls if key in values]


def test_every_method_runs_and_logs_loss_and_xi(make_spec, arch, method):
    spec = make_spec({"nca": arch, "pretrain": {"method": method}})
    p = spec.pretrain
    result, calls = logged(spec)
    assert steps_with(calls, records.PRETRAIN_LOSS) == list(range(1, p.steps + 1))
    xi_steps = steps_with(calls, records.PRETRAIN_XI)
    assert xi_steps == sorted({0, p.steps} | set(range(p.xi_every, p.steps + 1, p.xi_every)))
    for _, values in calls:
        for value in values.values():
            assert value == value and abs(value) < float("inf")
    last_xi = [v[records.PRETRAIN_XI] for _, v in calls if records.PRETRAIN_XI in v][-1]
    assert result.final_xi == last_xi >= 0.0
    assert result.nonfinite_replaced == 0
    nca = build_nca(spec, 0)
    assert set(result.state) == set(nca.params)
    assert all(result.state[k].shape == nca.params[k].shape for k in result.state)
    assert all(torch.isfinite(v).all() for v in result.state.values())


def test_loss_is_task_plus_bound_penalty(make_spec, method):
    _, calls = logged(make_spec({"pretrain": {"method": method}}))
    for _, values in calls[1:]:
        total = values[records.PRETRAIN_TASK_LOSS] + values[records.PRETRAIN_BOUND]
        assert values[records.PRETRAIN_LOSS] == pytest.approx(total, rel=1e-6)


@pytest.mark.parametrize("post", [True, False], ids=["post", "no-post"])
def test_fresh_mean_target_loss_by_hand(make_spec, post):
    """A fresh NCA outputs its readout of the untouched information (post-process) or the untouched
    lattice value: MSE against the mean."""
    spec = make_spec({"nca": {"post_process": post}})
    nca = build_nca(spec, 0)
    x = random_lattices(4, spec.nca, torch.Generator().manual_seed(1)).unsqueeze(1)
    positions = flat_index(nca.input_cells, spec.nca.width)
    inputs = torch.Generator().manual_seed(2)
    twin = torch.Generator().set_state(inputs.get_state())
    values = torch.rand(4, 1, 4, generator=twin) * 2 - 1
    target = values.mean(dim=-1)  # [4, 1]
    if post:
        from ncactl.nca import post_process
        before = read_outputs(torch.cat([x[:, :, :-1], post_process(nca.stacked(), x)], dim=2), nca.output_cells)
    else:
        before = read_outputs(x, nca.output_cells)
    expected = (before - target.unsqueeze(-1)).square().mean()
    loss, _ = mean_target_loss(nca.stacked(), nca, x, spec.pretrain, positions, inputs,
                               torch.Generator().manual_seed(3))
    assert float(loss.detach()) == pytest.approx(float(expected), rel=1e-6)


@pytest.mark.parametrize("pre", [True, False], ids=["pre", "no-pre"])
def test_explicit_does_not_change_the_post_process(make_spec, pre):
    spec = make_spec({"nca": {"pre_process": pre, "post_process": True}, "pretrain": {"method": "explicit"}})
    fresh = build_nca(spec, 0).params
    result, _ = logged(spec)
    for name in POST_PROCESS_PARAMS:
        assert torch.equal(result.state[name], fresh[name]), name
    changed = [n for n in result.state if not torch.equal(result.state[n], fresh[n])]
    assert "update_w" in changed and "update_b" in changed


def test_explicit_with_a_task_weight_trains_the_post_process_and_adds_the_mean_target(make_spec):
    spec = make_spec({"pretrain": {"method": "explicit", "explicit_task_weight": 2.0}})
    plain = make_spec({"pretrain": {"method": "explicit"}})
    fresh = build_nca(spec, 0).params
    result, log = logged(spec)
    _, plain_log = logged(plain)
    for name in POST_PROCESS_PARAMS:
        assert not torch.equal(result.state[name], fresh[name]), name
    task, plain_task = ([values[records.PRETRAIN_TASK_LOSS] for _, values in calls
                         if records.PRETRAIN_TASK_LOSS in values] for calls in (log, plain_log))
    assert task[0] > plain_task[0]  # 1/xi of the same first rollout plus a positive MSE


@pytest.mark.parametrize("method", ["standard", "implicit"])
@pytest.mark.parametrize("pre", [True, False], ids=["pre", "no-pre"])
def test_target_methods_train_the_readout(make_spec, method, pre):
    spec = make_spec({"nca": {"pre_process": pre, "post_process": True}, "pretrain": {"method": method}})
    fresh = build_nca(spec, 0).params
    result, _ = logged(spec)
    assert not torch.equal(result.state["readout_w"], fresh["readout_w"])
    assert not torch.equal(result.state["readout_b"], fresh["readout_b"])


def task_curve(make_spec, method: str, seed: int, lr: float, steps: int, arch: dict) -> list[float]:
    """The logged task loss of a pre-training whose every batch is fresh lattices (pool = batch =
    fresh_per_batch): the batches, inputs and fire masks then depend on the seed alone, not on the
    weights, so two learning rates meet the very same batches."""
    spec = make_spec({"nca": arch, "pretrain": {"method": method, "lr": lr, "steps": steps, "batch": 8, "pool_size": 8,
                                               "fresh_per_batch": 8, "xi_every": 1000}})
    _, calls = logged(spec, seed)
    return [values[records.PRETRAIN_TASK_LOSS] for _, values in calls if records.PRETRAIN_TASK_LOSS in values]


@pytest.mark.parametrize("method, steps", [("standard", 30), ("implicit", 80)])
def test_target_methods_lower_the_task_loss_on_the_same_batches(make_spec, method, steps):
    """Trained (lr 3e-3) against frozen (lr 1e-9) on identical batches, over the second half of the
    steps. The old architecture: the new one starts on the plateau of outputs near 0 that full-scale
    pre-training leaves only after ~150 steps of batch 32 (measured, results/ seed 0); at this size
    implicit's random positions need 80 steps to show (measured over seeds 0-2: 2 of 3 lower at 80)."""
    old = {"pre_process": False, "post_process": False}
    trained = task_curve(make_spec, method, 1, 3e-3, steps, old)[steps // 2:]
    frozen = task_curve(make_spec, method, 1, 1e-9, steps, old)[steps // 2:]
    assert sum(trained) < sum(frozen), (sum(trained), sum(frozen))
    assert sum(t < f for t, f in zip(trained, frozen, strict=True)) >= 0.6 * len(trained)


def test_explicit_pretraining_raises_xi_as_its_loss_of_1_over_xi_falls(make_spec):
    """The explicit loss is 1/xi (with the C(1) bootstrap while no point of C(r) is above the fit's
    floor): on the fixed xi protocol, training must lower that loss and raise the measured xi."""
    spec = make_spec({"nca": {"height": 8, "width": 8}, "pretrain": {"method": "explicit", "steps": 20, "xi_every": 20}})
    fresh = build_nca(spec, 0)
    result, calls = logged(spec, 0)
    trained = build_nca(spec, 0)
    trained.params.load_state_dict(result.state)
    with torch.no_grad():
        before, after = (float(explicit_loss(xi_record(n.stacked(), n, spec.pretrain, 0), spec.pretrain))
                         for n in (fresh, trained))
    assert after < before
    xi_before = measure_xi(fresh.stacked(), fresh, spec.pretrain, 0)
    assert calls[0][1][records.PRETRAIN_XI] == xi_before  # step 0 logs the fresh network's xi
    assert result.final_xi > xi_before


def spy_positions(monkeypatch) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    original = pretrain_module.run_steps

    def spy(params, x, values, positions, *args, **kwargs):
        seen.append(positions.clone())
        return original(params, x, values, positions, *args, **kwargs)

    monkeypatch.setattr(pretrain_module, "run_steps", spy)
    return seen


@pytest.mark.parametrize("method", ["implicit", "explicit"])
def test_random_methods_draw_input_positions_off_the_output_cells(make_spec, monkeypatch, arch, method):
    spec = make_spec({"nca": arch, "pretrain": {"method": method, "xi_every": 100}})
    nca = build_nca(spec, 0)
    outputs = set(flat_index(nca.output_cells, spec.nca.width).tolist())
    seen = spy_positions(monkeypatch)
    pretrain(spec, 0)
    assert len(seen) >= spec.pretrain.steps
    assert {p.shape for p in seen} <= {(spec.pretrain.batch, 4), (8, 4)}  # training, measure_xi
    for positions in seen:
        for row in positions.tolist():
            assert len(set(row)) == 4 and not set(row) & outputs
            assert all(0 <= cell < 36 for cell in row)
    assert len({tuple(p.flatten().tolist()) for p in seen}) > 1  # redrawn between steps
    assert len({tuple(row) for row in seen[-1].tolist()}) > 1  # per lattice


def test_standard_uses_the_control_tasks_input_cells(make_spec, monkeypatch):
    spec = make_spec({"pretrain": {"method": "standard"}})
    nca = build_nca(spec, 0)
    fixed = flat_index(nca.input_cells, spec.nca.width)
    seen = spy_positions(monkeypatch)
    pretrain(spec, 0)
    training = [p for p in seen if p.dim() == 1]  # measure_xi's rollouts use [B, K] positions
    assert len(training) == spec.pretrain.steps
    assert all(torch.equal(p, fixed) for p in training)


def test_random_positions_cover_every_non_output_cell(make_spec):
    spec = make_spec()
    nca = build_nca(spec, 0)
    positions = random_positions(500, 4, nca, torch.Generator().manual_seed(0))
    outputs = set(flat_index(nca.output_cells, 6).tolist())
    assert set(positions.flatten().tolist()) == set(range(36)) - outputs


def test_same_seed_same_result_different_seed_differs(make_spec, method):
    spec = make_spec({"pretrain": {"method": method}})
    a, calls_a = logged(spec, seed=3)
    b, calls_b = logged(spec, seed=3)
    c, _ = logged(spec, seed=4)
    assert calls_a == calls_b
    assert all(torch.equal(a.state[k], b.state[k]) for k in a.state)
    assert a.final_xi == b.final_xi
    assert any(not torch.equal(a.state[k], c.state[k]) for k in a.state)


@pytest.mark.parametrize("method", ["standard", "implicit"])
def test_diverging_pretraining_raises(make_spec, method):
    spec = make_spec({"pretrain": {"method": method, "lr": 1e30, "steps": 4}})
    with pytest.raises(records.TrainingDiverged):
        pretrain(spec, 0)


def correlated_frames(seed: int = 0) -> torch.Tensor:
    """Smoothed noise with a correlation length of a few cells: [T=16, 6 channels, 8, 8]."""
    noise = torch.randn(16 * 6, 1, 8, 8, generator=torch.Generator().manual_seed(seed))
    kernel = torch.ones(1, 1, 3, 3) / 9.0
    smooth = torch.nn.functional.conv2d(torch.nn.functional.pad(noise, (1, 1, 1, 1), mode="circular"), kernel)
    return smooth.view(16, 6, 8, 8)


def test_explicit_target_loss_matches_the_profile_to_an_exponential_of_the_target_xi(make_spec):
    from ncactl import criticality

    p = make_spec({"pretrain": {"method": "explicit-target"}}).pretrain
    frames = correlated_frames().requires_grad_(True)
    r, c = criticality.correlation_profile(frames.detach(), remove_spatial_mean=p.remove_spatial_mean)
    for xi_target in (1.0, 2.5, 6.0):
        by_hand = sum((float(c[i]) - math.exp(-float(r[i]) / xi_target)) ** 2 for i in range(1, len(r))) / (len(r) - 1)
        assert float(explicit_loss(frames.detach(), p, xi_target=xi_target)) == pytest.approx(by_hand, rel=1e-5)
    # a longer target asks for more correlation at r = 1: the gradient raises C(1) as 1/xi's does
    (toward_longer,) = torch.autograd.grad(explicit_loss(frames, p, xi_target=20.0), frames)
    (inverse,) = torch.autograd.grad(explicit_loss(frames, p), frames)
    assert float((toward_longer * inverse).sum()) > 0
    # uncorrelated noise is further from a target of a few cells than the smoothed record
    white = torch.randn(16, 6, 8, 8, generator=torch.Generator().manual_seed(5))
    assert float(explicit_loss(white, p, xi_target=2.5)) > float(explicit_loss(frames.detach(), p, xi_target=2.5))


def test_explicit_target_pretraining_freezes_the_post_process_and_aims_at_its_fraction(make_spec, monkeypatch):
    spec = make_spec({"pretrain": {"method": "explicit-target", "xi_target_fraction": 0.25}})
    targets = []
    real = pretrain_module.explicit_loss

    def spy(frames, p, xi_target=None):
        targets.append(xi_target)
        return real(frames, p, xi_target)

    monkeypatch.setattr(pretrain_module, "explicit_loss", spy)
    fresh = build_nca(spec, 0).params
    result, _ = logged(spec)
    assert targets and set(targets) == {0.25 * min(spec.nca.height, spec.nca.width)}
    for name in POST_PROCESS_PARAMS:
        assert torch.equal(result.state[name], fresh[name]), name
