"""Tests for ncactl.criticality (docs/method.md section 6) and the Ising figures."""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from ncactl.criticality import (
    ISING_TC,
    correlation_length,
    correlation_profile,
    fit_inverse_correlation_length,
    ising_study,
)
from ncactl.criticality import _simulate as ising_chains


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def inverse_correlation_length(x: torch.Tensor, *, normalisation: str = "ratio", **fit) -> torch.Tensor:
    """``1 / xi`` of a record [T, C, H, W] by the explicit loss's path: profile, then the fit."""
    r, c = correlation_profile(x, normalisation=normalisation)
    return fit_inverse_correlation_length(r, c, **fit)


def ising_metropolis(size: int, temperature, *, replicas: int, generator: torch.Generator,
                     hot_start: bool | None = None, **sweeps) -> torch.Tensor:
    """``ising_study``'s simulation of ``replicas`` chains (one temperature or one each), float [T, R, L, L]."""
    temps = torch.as_tensor(temperature, dtype=torch.float64).flatten().expand(replicas)
    return ising_chains(size, temps, generator=generator, hot_start=hot_start, **sweeps).float()


def ising_scan(size: int, temperatures, **options) -> list[dict]:
    return ising_study(size, temperatures, **options)[0]


def _ar_field(frames: int, channels: int, size: int, xi: float, generator: torch.Generator):
    """Periodic Gaussian field, white in time, separable circular AR(1) in space.

    Returns the field [T, C, L, L] (float64) and the exact axis correlation rho(r), r = 0..L/2,
    which is ``exp(-r / xi)`` up to the torus images ``phi^(L - r)``.
    """
    phi = math.exp(-1.0 / xi)
    kernel = phi ** torch.arange(size, dtype=torch.float64) / (1.0 - phi**size)
    spectrum = torch.fft.fft(kernel)
    noise = torch.randn(frames, channels, size, size, generator=generator, dtype=torch.float64)
    field = torch.fft.ifft2(torch.fft.fft2(noise) * spectrum[:, None] * spectrum[None, :]).real
    autocov = torch.fft.ifft(spectrum.abs().square()).real
    rho = (autocov / autocov[0])[: size // 2 + 1]
    return field, rho


def _gaussian_ratio(rho: torch.Tensor) -> torch.Tensor:
    """E[XY] / E[|X||Y|] for a standard bivariate normal with correlation rho."""
    rho = rho.clamp(-1.0, 1.0)
    abs_moment = (2.0 / math.pi) * (torch.sqrt(1.0 - rho.square()) + rho * torch.asin(rho))
    return rho / abs_moment


# --------------------------------------------------------------------------------------------
# correlation_profile
# --------------------------------------------------------------------------------------------


def _brute_force_profile(x: torch.Tensor, normalisation: str, remove_spatial_mean: bool):
    """Explicit loops over site pairs, by displacement (periodic), then along the two axes."""
    x = x.double()
    if remove_spatial_mean:
        x = x - x.mean(dim=(-2, -1), keepdim=True)
    d = x - x.mean(dim=0, keepdim=True)
    n_t, n_c, h, w = x.shape
    max_r = min(h, w) // 2
    per_channel = []
    for c in range(n_c):
        profile = []
        for r in range(max_r + 1):
            num = den = 0.0
            for dy, dx in ((r, 0), (0, r)):
                for i in range(h):
                    for j in range(w):
                        a = d[:, c, i, j]
                        b = d[:, c, (i + dy) % h, (j + dx) % w]
                        num += float((a * b).mean())
                        if normalisation == "ratio":
                            den += float((a.abs() * b.abs()).mean())
                        else:
                            den += float(a.square().mean().sqrt() * b.square().mean().sqrt())
            profile.append(num / den)
        per_channel.append(profile)
    return np.mean(per_channel, axis=0)


@pytest.mark.parametrize("normalisation", ["ratio", "pearson"])
@pytest.mark.parametrize("remove_spatial_mean", [False, True])
def test_fft_profile_equals_brute_force_pair_average(normalisation, remove_spatial_mean):
    x = torch.randn(20, 2, 5, 6, generator=_gen(0), dtype=torch.float64)
    x = x + 0.7 * x.roll(1, -1) + 0.5 * x.roll(1, -2)  # some spatial correlation
    r, c = correlation_profile(x, normalisation=normalisation,
                               remove_spatial_mean=remove_spatial_mean)
    expected = _brute_force_profile(x, normalisation, remove_spatial_mean)
    assert r.tolist() == [0.0, 1.0, 2.0]
    np.testing.assert_allclose(c.numpy(), expected, rtol=1e-10, atol=1e-12)
    assert c[0].item() == pytest.approx(1.0)


def test_profile_float32_matches_float64():
    x = torch.randn(30, 3, 8, 8, generator=_gen(1), dtype=torch.float64)
    _, c64 = correlation_profile(x)
    _, c32 = correlation_profile(x.float())
    np.testing.assert_allclose(c32.numpy(), c64.numpy(), atol=1e-5)


def test_profile_rejects_bad_input():
    with pytest.raises(ValueError):
        correlation_profile(torch.zeros(5, 4, 4))
    with pytest.raises(ValueError):
        correlation_profile(torch.zeros(5, 1, 4, 4), normalisation="spearman")
    with pytest.raises(ValueError):
        correlation_profile(torch.zeros(5, 1, 4, 4), max_r=3)


# --------------------------------------------------------------------------------------------
# correlation_length on fields of known correlation length
# --------------------------------------------------------------------------------------------


def test_fit_recovers_exact_exponential():
    r = torch.arange(9, dtype=torch.float64)
    for xi in (0.7, 2.0, 6.0):
        c = 0.8 * torch.exp(-r / xi)
        kappa = fit_inverse_correlation_length(r, c, floor=1e-6)
        assert kappa.item() == pytest.approx(1.0 / xi, rel=1e-10)


def test_anchored_fit_recovers_a_pure_exponential_and_is_not_gamed_by_a_rising_profile():
    r = torch.arange(5, dtype=torch.float64)
    for xi in (0.7, 2.0, 6.0):
        kappa = fit_inverse_correlation_length(r, torch.exp(-r / xi), floor=1e-9, anchored=True)
        assert kappa.item() == pytest.approx(1.0 / xi, rel=1e-6)
    rising = torch.tensor([1.0, 0.08, 0.21, 0.18, 0.19], dtype=torch.float64, requires_grad=True)
    free = fit_inverse_correlation_length(r, rising, fit_max=3.0)
    anchored = fit_inverse_correlation_length(r, rising, fit_max=3.0, anchored=True)
    assert free.item() == pytest.approx(1e-3)  # clamped: xi = 1000, the explicit loss's trap
    assert 0.5 < anchored.item() < 2.5  # -log C(r) / r is 2.5, 0.78, 0.57 at r = 1, 2, 3
    anchored.backward()
    assert rising.grad[1:4].lt(0).all()  # raising any C(r) lowers 1/xi: a gradient to follow
    assert rising.grad[4] == 0  # outside the window
    checkerboard = torch.tensor([1.0, 0.005, 0.96, 0.005, 0.93], dtype=torch.float64)
    assert fit_inverse_correlation_length(r, checkerboard, fit_max=3.0, anchored=True).item() > 1.0
    assert fit_inverse_correlation_length(r, checkerboard, fit_max=3.0).item() < 0.05  # free fit: xi > 20


def test_synthetic_fields_are_ranked_and_recovered():
    # Gaussian field, white in time, separable AR(1) in space on a 32 x 32 torus: the pearson
    # profile along an axis is rho(r) = exp(-r/xi) up to torus images phi^(L-r) (+1.9% on the
    # fitted xi at xi = 5, r <= 8). The ratio profile is rho / E|X||Y| = rho / g(rho) for a
    # Gaussian field, a known function whose fit we compute. Over 8 seeds the sampling spread
    # (200 frames x 4 channels) was at most 1.1% (pearson) and 1.4% (ratio) of xi, so 5% (true
    # xi) and 4% (analytic ratio expectation) are > 3 sigma plus the image bias.
    size = 32
    r = torch.arange(size // 2 + 1, dtype=torch.float64)
    pearson, ratio = [], []
    for k, xi in enumerate((1.5, 3.0, 5.0)):
        x, rho = _ar_field(200, 4, size, xi, _gen(10 + k))
        xi_pearson = correlation_length(x, normalisation="pearson").item()
        xi_ratio = correlation_length(x).item()
        xi_ratio_expected = 1.0 / fit_inverse_correlation_length(
            r, _gaussian_ratio(rho), fit_max=size / 4).item()
        assert xi_pearson == pytest.approx(xi, rel=0.05)
        assert xi_ratio == pytest.approx(xi_ratio_expected, rel=0.04)
        pearson.append(xi_pearson)
        ratio.append(xi_ratio)
    assert pearson == sorted(pearson) and ratio == sorted(ratio)
    assert pearson[0] * 2 < pearson[2]


def test_inverse_is_reciprocal_of_length():
    x, _ = _ar_field(100, 2, 16, 2.0, _gen(3))
    kappa = inverse_correlation_length(x)
    xi = correlation_length(x)
    assert (kappa * xi).item() == pytest.approx(1.0, rel=1e-12)


# --------------------------------------------------------------------------------------------
# Dead channels, gradients
# --------------------------------------------------------------------------------------------


def _finite_grad(fn, x: torch.Tensor) -> torch.Tensor:
    x = x.clone().requires_grad_(True)
    value = fn(x)
    value.backward()
    assert torch.isfinite(value).all()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    return x.grad


@pytest.mark.parametrize("normalisation", ["ratio", "pearson"])
def test_dead_channel_is_masked_with_finite_gradients(normalisation):
    live, _ = _ar_field(60, 1, 12, 2.0, _gen(4))
    live = live.float()
    dead = torch.full_like(live, 3.25)  # constant in time (and space)
    x = torch.cat([live, dead], dim=1)
    _, c_both = correlation_profile(x, normalisation=normalisation)
    _, c_live = correlation_profile(live, normalisation=normalisation)
    assert torch.isfinite(c_both).all()
    np.testing.assert_allclose(c_both.numpy(), c_live.numpy(), atol=1e-6)

    for fn in (correlation_length, inverse_correlation_length):
        grad = _finite_grad(partial(fn, normalisation=normalisation), x)
        assert grad[:, 1].abs().max().item() == 0.0
        assert grad[:, 0].abs().max().item() > 0.0
    assert correlation_length(x, normalisation=normalisation).item() == pytest.approx(
        correlation_length(live, normalisation=normalisation).item(), rel=1e-4)


@pytest.mark.parametrize("value", [0.0, 1.5])
@pytest.mark.parametrize("normalisation", ["ratio", "pearson"])
def test_all_dead_input_gives_documented_finite_values(value, normalisation):
    spatial = torch.randn(1, 3, 8, 8, generator=_gen(5))  # static pattern, no time variation
    x = (spatial * value).expand(10, 3, 8, 8).contiguous()
    _, c = correlation_profile(x, normalisation=normalisation)
    assert torch.equal(c, torch.zeros_like(c))
    grad = _finite_grad(lambda v: correlation_length(v, normalisation=normalisation), x)
    assert grad.abs().max().item() == 0.0
    assert correlation_length(x, normalisation=normalisation).item() == 0.0
    kappa = inverse_correlation_length(x, normalisation=normalisation)
    assert kappa.item() == pytest.approx(math.log(100.0))  # log(1/floor) / fit_min
    grad = _finite_grad(lambda v: inverse_correlation_length(v, normalisation=normalisation), x)
    assert grad.abs().max().item() == 0.0


@pytest.mark.parametrize("normalisation", ["ratio", "pearson"])
def test_single_active_site_is_finite(normalisation):
    # One fluctuating site: numerator and denominator vanish at every r >= 1.
    x = torch.zeros(30, 1, 8, 8)
    x[:, 0, 3, 4] = torch.randn(30, generator=_gen(6))
    _, c = correlation_profile(x, normalisation=normalisation)
    assert c[0].item() == pytest.approx(1.0) and c[1:].abs().max().item() == 0.0
    for fn in (correlation_length, inverse_correlation_length):
        _finite_grad(partial(fn, normalisation=normalisation), x)


@pytest.mark.parametrize("normalisation", ["ratio", "pearson"])
@pytest.mark.parametrize("fit_max", [1.0, 3.0])  # the one-point and the least-squares branch
def test_correlation_length_gradcheck(normalisation, fit_max):
    # 3 frames of 2 x 6 x 6: C(1..3) stays well above the floor (0.5-0.85), so both fit branches
    # run; gradcheck's cost is linear in the 216 inputs (6 frames took twice as long, same branches)
    x, _ = _ar_field(3, 2, 6, 2.0, _gen(7))
    x = x.clone().requires_grad_(True)
    # Exact gradient of the returned value: weights must move with C (detach_weights=False).
    kwargs = dict(normalisation=normalisation, fit_max=fit_max, detach_weights=False)
    assert torch.autograd.gradcheck(lambda v: correlation_length(v, **kwargs), (x,))
    assert torch.autograd.gradcheck(lambda v: inverse_correlation_length(v, **kwargs), (x,))
    assert torch.autograd.gradcheck(
        lambda v: correlation_profile(v, normalisation=normalisation, remove_spatial_mean=True)[1],
        (x,))


def test_detached_weights_give_the_frozen_weight_gradient():
    # Default: d kappa / d C_k = -w_k (r_k - r_bar) / (S_xx C_k), weights w = C^2 held fixed.
    r = torch.arange(6, dtype=torch.float64)
    c = torch.tensor([1.0, 0.6, 0.33, 0.2, 0.005, 0.04], dtype=torch.float64, requires_grad=True)
    fit_inverse_correlation_length(r, c, fit_max=5.0).backward()
    use = torch.tensor([False, True, True, True, False, True])
    w = torch.where(use, c.detach().square(), torch.zeros(6, dtype=torch.float64))
    r_bar = (w * r).sum() / w.sum()
    sxx = (w * (r - r_bar).square()).sum()
    expected = -w * (r - r_bar) / (sxx * c.detach())
    np.testing.assert_allclose(c.grad.numpy(), expected.numpy(), rtol=1e-12, atol=1e-15)
    # The default and exact gradients agree in direction on a realistic record.
    x, _ = _ar_field(40, 2, 16, 2.0, _gen(9))
    g_default = _finite_grad(inverse_correlation_length, x).flatten()
    g_exact = _finite_grad(lambda v: inverse_correlation_length(v, detach_weights=False),
                           x).flatten()
    assert torch.nn.functional.cosine_similarity(g_default, g_exact, dim=0).item() > 0.99


# --------------------------------------------------------------------------------------------
# The trivial optimum: a synchronously oscillating lattice
# --------------------------------------------------------------------------------------------


def test_synchronous_oscillation_is_not_long_range_with_mean_removal():
    frames, size = 200, 16
    noise, _ = _ar_field(frames, 2, size, 1.5, _gen(8))
    t = torch.arange(frames, dtype=torch.float64)
    x = torch.sin(0.3 * t)[:, None, None, None] + 0.2 * noise
    _, c_plain = correlation_profile(x)
    assert c_plain.min().item() > 0.95  # C(r) ~ 1 at every r: the trivial optimum
    assert correlation_length(x).item() > 100.0
    xi_removed = correlation_length(x, remove_spatial_mean=True).item()
    # The oscillation is spatially uniform, so removing the frame mean leaves exactly the noise
    # (with its own mean removed); that removal shortens xi a little on a 16 x 16 lattice
    # (1.39-1.45 against 1.65-1.71 over 8 seeds), hence 25% against the noise's plain xi.
    assert xi_removed == pytest.approx(
        correlation_length(noise, remove_spatial_mean=True).item(), rel=1e-9)
    assert xi_removed == pytest.approx(correlation_length(noise).item(), rel=0.25)
    assert xi_removed < 2.0


def test_flat_profile_is_clamped_at_max_xi():
    frames = 50
    t = torch.arange(frames, dtype=torch.float32)
    x = torch.sin(0.5 * t)[:, None, None, None].expand(frames, 1, 8, 8).contiguous()
    assert correlation_length(x).item() == pytest.approx(1e3)
    assert correlation_length(x, max_xi=50.0).item() == pytest.approx(50.0)
    assert inverse_correlation_length(x).item() == pytest.approx(1e-3)
    _finite_grad(inverse_correlation_length, x)
    # Removing the frame mean leaves only rounding residue: a dead channel, not a signal.
    x = (x * 0.37 + 1.1).contiguous()
    _, c = correlation_profile(x, remove_spatial_mean=True)
    assert torch.equal(c, torch.zeros_like(c))
    assert correlation_length(x, remove_spatial_mean=True).item() == 0.0
    _finite_grad(partial(correlation_length, remove_spatial_mean=True), x)


# --------------------------------------------------------------------------------------------
# Ising
# --------------------------------------------------------------------------------------------


def test_ising_metropolis_shapes_starts_and_determinism():
    kwargs = dict(replicas=3, equilibration_sweeps=5, record_sweeps=4)
    a = ising_metropolis(8, [1.0, 2.0, 5.0], generator=_gen(0), **kwargs)
    b = ising_metropolis(8, [1.0, 2.0, 5.0], generator=_gen(0), **kwargs)
    assert a.shape == (4, 3, 8, 8) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert set(a.unique().tolist()) <= {-1.0, 1.0}
    # Cold start below Tc stays magnetised; hot start above Tc stays disordered.
    assert a[:, 0].mean().item() > 0.9
    assert abs(a[:, 2].mean().item()) < 0.5
    zero_sweeps = ising_metropolis(8, 1.0, replicas=2, equilibration_sweeps=0, record_sweeps=1,
                                   generator=_gen(1), hot_start=True)
    assert abs(zero_sweeps.mean().item()) < 0.5


def test_ising_magnetisation_at_low_temperature_matches_onsager():
    # Spontaneous magnetisation (1 - sinh(2/T)^-4)^(1/8) = 0.9865 at T = 1.5.
    spins = ising_metropolis(16, 1.5, replicas=4, equilibration_sweeps=100, record_sweeps=200,
                             generator=_gen(2))
    exact = (1.0 - math.sinh(2.0 / 1.5) ** -4) ** 0.125
    assert spins.mean(dim=(-2, -1)).abs().mean().item() == pytest.approx(exact, abs=0.005)


ISING_TEMPERATURES = [1.9, 2.0, 2.1, 2.2, 2.3, 2.4, 2.6, 3.0]


def test_ising_xi_peaks_near_exact_tc():
    # docs/criticality.md: L = 16, 1000 + 1000 sweeps, median over 8 replicas peaks at 2.20-2.30;
    # seeds 0-15 here all peaked at 2.2 or 2.3 with the ends >= 4.5x lower.
    rows = ising_scan(16, ISING_TEMPERATURES, replicas=8, equilibration_sweeps=1000,
                      record_sweeps=1000, seed=0)
    frame = pd.DataFrame(rows)
    assert len(frame) == 8 * len(ISING_TEMPERATURES)
    median = frame.groupby("temperature")["xi"].median()
    peak_t = median.idxmax()
    assert 2.15 <= peak_t <= 2.40
    assert median[1.9] * 3 < median.max()
    assert median[3.0] * 3 < median.max()
    assert 2.15 < ISING_TC < 2.40
    # Exponential fit over r <= L/4 at T = 3 gives ~1.45 (docs/criticality.md), not the exact 2.137.
    assert median[3.0] == pytest.approx(1.45, abs=0.1)


def test_ising_scan_rows_match_the_public_estimator():
    kwargs = dict(replicas=2, equilibration_sweeps=20, record_sweeps=30, seed=3)
    calls = []
    scan, profiles = ising_study(8, [2.0, 3.0], progress=lambda d, t: calls.append((d, t)),
                                 **kwargs)
    assert calls and calls[-1] == (50, 50)  # one batched chunk of 20 + 30 sweeps
    assert [(row["temperature"], row["replica"]) for row in scan] == [
        (2.0, 0), (2.0, 1), (3.0, 0), (3.0, 1)]
    assert (scan, profiles) == ising_study(8, [2.0, 3.0], **kwargs)  # deterministic
    # Re-run the same simulation by hand and score each replica as a [T, 1, L, L] record.
    spins = ising_metropolis(8, torch.tensor([2.0, 2.0, 3.0, 3.0]), replicas=4,
                             equilibration_sweeps=20, record_sweeps=30, generator=_gen(3))
    for k, row in enumerate(scan):
        xi = correlation_length(spins[:, k: k + 1]).item()
        assert row["xi"] == pytest.approx(xi, rel=1e-5)
    _, c = correlation_profile(spins[:, 2:4])
    mine = [row["c"] for row in profiles if row["temperature"] == 3.0]
    np.testing.assert_allclose(mine, c.numpy(), rtol=1e-5, atol=1e-6)
    assert {row["r"] for row in profiles} == {0.0, 1.0, 2.0, 3.0, 4.0}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def test_render_ising_figures_writes_pngs(tmp_path: Path):
    from ncactl.report.ising_figure import render_ising_figures

    rng = np.random.default_rng(0)
    temps = [2.0, 2.2, 2.3, 3.0]
    scan = pd.DataFrame([
        {"L": size, "temperature": t, "replica": k, "xi": float(rng.uniform(1, 8))}
        for size in (16, 32) for t in temps for k in range(4)
    ])
    profiles = pd.DataFrame([
        {"L": size, "temperature": t, "r": float(r), "c": float(np.exp(-r / t) - 0.05 * (r > 6))}
        for size in (16, 32) for t in temps for r in range(size // 2 + 1)
    ])
    paths = render_ising_figures(scan, profiles, tmp_path / "figs")
    assert sorted(p.name for p in paths) == [
        "ising_correlation_profiles.png", "ising_xi_vs_temperature.png"]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 5000
