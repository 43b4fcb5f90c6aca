"""The input-reach diagnostic: its regression, a blind NCA, determinism."""

from __future__ import annotations

import torch

from ncactl.nca import NCA
from ncactl.reach import input_reach, r_squared


def test_r_squared_is_one_for_a_linear_feature_and_near_zero_for_noise() -> None:
    g = torch.Generator().manual_seed(0)
    inputs = torch.rand(2000, 3, generator=g)
    features = torch.stack([2 * inputs[:, 0] - inputs[:, 2] + 1, torch.randn(2000, generator=g),
                            torch.full((2000,), 0.5)], dim=1)
    r2 = r_squared(features, inputs)
    assert abs(float(r2[0]) - 1.0) < 1e-9
    assert 0.0 <= float(r2[1]) < 0.01
    assert float(r2[2]) == 0.0  # no variance: no reach


def test_a_fresh_nca_is_blind_at_its_output_cells(tiny_spec) -> None:
    # the last layer starts at zero, so nothing written at the input cells can travel
    nca = NCA(tiny_spec.nca, 4, 2, torch.Generator().manual_seed(0))
    reach = input_reach(nca.stacked(), nca, torch.Generator().manual_seed(1), samples=256)
    assert reach["r2_max"] < 0.1
    assert set(reach) == {"r2_median", "r2_max", "feature_std", "r2_obs0", "r2_obs1", "r2_obs2", "r2_obs3"}


def test_reach_is_reproducible_for_one_seed(tiny_spec) -> None:
    nca = NCA(tiny_spec.nca, 4, 2, torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in nca.params.values():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    first = input_reach(nca.stacked(), nca, torch.Generator().manual_seed(3), samples=64)
    second = input_reach(nca.stacked(), nca, torch.Generator().manual_seed(3), samples=64)
    assert first == second
