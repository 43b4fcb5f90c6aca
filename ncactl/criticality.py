"""Dynamic correlation function, correlation length and a 2D Ising test bed (docs/method.md section 6).

The estimator follows the thesis (eq. 3/4): for a record ``x[t, c, i, j]`` every site is centred
in time, ``d = x - <x>_t``, and the dynamic correlation between two sites is
``<d_i d_j>_t / <|d_i| |d_j|>_t`` ("ratio" normalisation; "pearson" divides by the product of the
two temporal standard deviations instead). Numerator and denominator are each averaged over all
site pairs at the same lattice displacement, *then* divided (eq. 4 sums both over the lattice);
one FFT per channel gives every displacement at once. The lattice is treated as a torus: a
displacement wraps around the edges. That is exact for the periodic Ising model; for a
zero-padded NCA lattice the wrapped pairs are a small bias at large ``r``, which the default fit
range (``r <= L/4``) keeps out of the fit.

``C(r)`` is the profile along the two lattice axes, averaged over live channels (a channel with
no temporal variance is masked, never divided by). ``xi`` comes from a weighted log-linear least
squares fit of ``C(r) ~ A exp(-r / xi)`` in closed form, so ``1 / xi`` can serve as a loss.

The Ising part (checkerboard Metropolis, J = 1, periodic) is the validation the method asks for:
see ``docs/criticality.md`` for what a correct estimator must show. The exact critical
temperature is ``ISING_TC = 2.269``; the thesis's 2.18 is a property of its protocol.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

__all__ = [
    "ISING_TC",
    "correlation_profile",
    "correlation_length",
    "fit_inverse_correlation_length",
    "ising_study",
]

ISING_TC: float = 2.0 / math.log(1.0 + math.sqrt(2.0))
"""Exact critical temperature of the 2D Ising model (Onsager), J = k_B = 1."""

_NORMALISATIONS = ("ratio", "pearson")
_DEFAULT_MAX_XI = 1e3
# Budget (elements) for one FFT pass in the Ising scan; bounds memory at large L / long records.
_PROFILE_CHUNK_ELEMENTS = 1 << 24
_RECORD_CHUNK_BYTES = 1 << 28

ProgressCallback = Callable[[int, int], None]


# --------------------------------------------------------------------------------------------
# Correlation profile
# --------------------------------------------------------------------------------------------


def _lattice_autocorrelation(a: torch.Tensor) -> torch.Tensor:
    """Sum over leading dims of the circular autocorrelation over the last two dims.

    Args:
        a: real tensor [T, C, H, W].

    Returns:
        [C, H, W]: ``out[c, dy, dx] = sum_t sum_ij a[t, c, i, j] a[t, c, i + dy, j + dx]``
        (indices modulo H, W).
    """
    h, w = a.shape[-2:]
    spectrum = torch.fft.rfft2(a)
    power = (spectrum.real.square() + spectrum.imag.square()).sum(dim=0)
    return torch.fft.irfft2(power, s=(h, w))


def _static_autocorrelation(s: torch.Tensor) -> torch.Tensor:
    """Circular autocorrelation over the last two dims of [C, H, W] (no time axis)."""
    return _lattice_autocorrelation(s.unsqueeze(0))


def _axis_profile(grid: torch.Tensor, max_r: int) -> torch.Tensor:
    """Mean of a [C, H, W] displacement map at (r, 0) and (0, r), r = 0..max_r -> [C, max_r+1].

    The map of a real autocorrelation is symmetric under r -> -r, so the two negative axes add
    nothing.
    """
    along_y = grid[:, : max_r + 1, 0]
    along_x = grid[:, 0, : max_r + 1]
    return 0.5 * (along_y + along_x)


def _safe_divide(num: torch.Tensor, den: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``num / den`` where ``valid``, else 0, with no NaN/Inf in the backward pass either."""
    den_safe = torch.where(valid, den, torch.ones_like(den))
    return torch.where(valid, num / den_safe, torch.zeros_like(num))


def _channel_profiles(
    x: torch.Tensor,
    *,
    normalisation: str,
    remove_spatial_mean: bool,
    max_r: int | None,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-channel correlation profiles.

    Args:
        x: float tensor [T, C, H, W].

    Returns:
        r: float tensor [R] (0..max_r); c: float tensor [C, R], 0 for dead channels;
        live: bool tensor [C].
    """
    if x.dim() != 4:
        raise ValueError(f"x must have shape [T, C, H, W], got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"x must be a float tensor, got {x.dtype}")
    if normalisation not in _NORMALISATIONS:
        raise ValueError(f"normalisation must be one of {_NORMALISATIONS}, got {normalisation!r}")
    t_len, _, h, w = x.shape
    if t_len < 2:
        raise ValueError("a correlation in time needs at least 2 frames")
    max_r = min(h, w) // 2 if max_r is None else int(max_r)
    if not 0 <= max_r <= min(h, w) // 2:
        raise ValueError(f"max_r must lie in [0, {min(h, w) // 2}], got {max_r}")

    # The dead-channel scale comes from the input itself: after removing the spatial mean of a
    # uniform channel only rounding residue is left, which must not count as signal.
    channel_ms = x.detach().square().mean(dim=(0, -2, -1))
    if remove_spatial_mean:
        x = x - x.mean(dim=(-2, -1), keepdim=True)
    d = x - x.mean(dim=0, keepdim=True)
    # A second pass removes the rounding residue of the first (a constant site would otherwise
    # keep a constant offset d = x - fl(mean x) and look correlated with itself).
    d = d - d.mean(dim=0, keepdim=True)

    # Dead: temporal variance at or below eps^2 times the channel's mean square (relative), or
    # so small that products of fluctuations would underflow (absolute).
    var_floor = eps**2 * channel_ms + math.sqrt(torch.finfo(x.dtype).tiny)  # [C]
    site_var = d.detach().square().mean(dim=0)  # [C, H, W]
    live = site_var.mean(dim=(-2, -1)) > var_floor

    n_pairs = t_len * h * w
    numerator = _lattice_autocorrelation(d) / n_pairs
    if normalisation == "ratio":
        denominator = _lattice_autocorrelation(d.abs()) / n_pairs
    else:
        var = d.square().mean(dim=0)
        # sqrt has an infinite slope at 0: sites without fluctuation get std 0 off the graph.
        has_var = site_var > var_floor[:, None, None]
        std = torch.where(has_var, torch.sqrt(torch.where(has_var, var, torch.ones_like(var))),
                          torch.zeros_like(var))
        denominator = _static_autocorrelation(std) / (h * w)

    num_r = _axis_profile(numerator, max_r)
    den_r = _axis_profile(denominator, max_r)
    den0 = denominator[:, 0, 0].detach().clamp_min(0.0)
    valid = live[:, None] & (den_r.detach() > eps * den0[:, None]) & (den_r.detach() > 0)
    c = _safe_divide(num_r, den_r, valid)
    r = torch.arange(max_r + 1, dtype=x.dtype, device=x.device)
    return r, c, live


def _mean_over_live(c: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """Mean of [C, R] profiles over live channels -> [R]; all zeros when none is live."""
    weights = live.to(c.dtype)
    total = (c * weights[:, None]).sum(dim=0)
    return total / weights.sum().clamp_min(1.0)


def correlation_profile(
    x: torch.Tensor,
    *,
    normalisation: str = "ratio",
    remove_spatial_mean: bool = False,
    max_r: int | None = None,
    eps: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Dynamic correlation function C(r) of a lattice record, differentiable w.r.t. ``x``.

    Per channel: ``d = x - <x>_t`` at every site; ``N(delta) = mean_i <d_i d_{i+delta}>_t`` and
    ``D(delta) = mean_i <|d_i| |d_{i+delta}|>_t`` ("ratio", the thesis's eq. 4) or
    ``D(delta) = mean_i std_i std_{i+delta}`` ("pearson"), both averaged over all sites ``i`` at
    displacement ``delta`` on the torus (FFT), then averaged over the two axis displacements
    (r, 0) and (0, r), and only then divided: ``C(r) = N(r) / D(r)``. So ``C(0) = 1`` and
    ``|C(r)| <= 1``. The result is the mean of the per-channel ``C(r)`` over live channels.

    A channel is dead (masked, contributes nothing, gets zero gradient) when its temporal
    standard deviation is at most ``eps`` times its rms value. With no live channel ``C`` is all
    zeros. Displacements whose denominator is below ``eps * D(0)`` give 0 (no 0/0).

    Args:
        x: float tensor [T, C, H, W], time first.
        normalisation: "ratio" (thesis) or "pearson".
        remove_spatial_mean: subtract each frame's spatial mean per channel before centring in
            time, so that a lattice oscillating or drifting as a whole is not scored as
            long-range correlated.
        max_r: largest distance; default ``min(H, W) // 2``.
        eps: relative threshold for dead channels and vanishing denominators.

    Returns:
        r: float tensor [R] with r = 0..max_r; c: float tensor [R].
    """
    r, c, live = _channel_profiles(
        x, normalisation=normalisation, remove_spatial_mean=remove_spatial_mean,
        max_r=max_r, eps=eps,
    )
    return r, _mean_over_live(c, live)


# --------------------------------------------------------------------------------------------
# Correlation length
# --------------------------------------------------------------------------------------------


def _fit(
    r: torch.Tensor,
    c: torch.Tensor,
    *,
    fit_min: float,
    fit_max: float,
    floor: float,
    max_xi: float,
    detach_weights: bool,
    anchored: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched weighted log-linear fit; see ``correlation_length`` for the rules.

    ``anchored`` fits ``log C(r) = -r / xi`` (the line through ``C(0) = 1``, no amplitude)
    instead of ``log A - r / xi``, unweighted, on every r of the window with ``log(floor + C^+)``.

    Args:
        r: float tensor [R]; c: float tensor [..., R].

    Returns:
        kappa: float tensor [...] (1/xi); has_points: bool tensor [...] (at least one point).
    """
    if anchored:
        return _anchored_fit(r, c, fit_min=fit_min, fit_max=fit_max, floor=floor, max_xi=max_xi)
    c_det = c.detach()
    use = (r >= fit_min) & (r <= fit_max) & (c_det > floor)
    w_source = c_det if detach_weights else c
    w = torch.where(use, w_source.square(), torch.zeros_like(c))
    y = torch.log(torch.where(use, c, torch.ones_like(c)))
    n_points = use.sum(dim=-1)

    sw = w.sum(dim=-1)
    sw_safe = torch.where(sw > 0, sw, torch.ones_like(sw))
    r_bar = (w * r).sum(dim=-1) / sw_safe
    y_bar = (w * y).sum(dim=-1) / sw_safe
    dr = torch.where(use, r - r_bar[..., None], torch.zeros_like(c))
    sxx = (w * dr.square()).sum(dim=-1)
    sxy = (w * dr * (y - y_bar[..., None])).sum(dim=-1)
    several = (n_points >= 2) & (sxx.detach() > 0)
    kappa_ls = -sxy / torch.where(several, sxx, torch.ones_like(sxx))
    single = (n_points == 1) & (r_bar.detach() > 0)
    kappa_one = -y_bar / torch.where(single, r_bar, torch.ones_like(r_bar))

    kappa_none = torch.full_like(sw, math.log(1.0 / floor) / max(fit_min, 1.0))
    kappa = torch.where(several, kappa_ls, torch.where(single, kappa_one, kappa_none))
    return kappa.clamp_min(1.0 / max_xi), several | single


def _anchored_fit(r: torch.Tensor, c: torch.Tensor, *, fit_min: float, fit_max: float, floor: float,
                  max_xi: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Least squares of ``log(floor + C^+) = -r / xi`` over every r of the window, unweighted.

    A point cannot leave the fit by dropping below the floor, and no C^2 weight makes low points
    irrelevant (explicit pre-training exploited both: C(r) = [1, .01, .96, .15, .93]).
    """
    window = (r >= fit_min) & (r <= fit_max)
    rw = torch.where(window, r, torch.zeros_like(r))
    kappa = -(rw * torch.log(floor + c.clamp_min(0.0))).sum(dim=-1) / rw.square().sum().clamp_min(1e-12)
    return kappa.clamp_min(1.0 / max_xi), torch.ones_like(kappa, dtype=torch.bool)


def _check_fit_args(floor: float, max_xi: float) -> None:
    if not 0.0 < floor < 1.0:
        raise ValueError(f"floor must lie in (0, 1), got {floor}")
    if not max_xi > 0.0:
        raise ValueError(f"max_xi must be positive, got {max_xi}")


def fit_inverse_correlation_length(
    r: torch.Tensor,
    c: torch.Tensor,
    *,
    fit_min: float = 1.0,
    fit_max: float | None = None,
    floor: float = 0.01,
    max_xi: float = _DEFAULT_MAX_XI,
    detach_weights: bool = True,
    anchored: bool = False,
) -> torch.Tensor:
    """``1 / xi`` of given profiles, by the fit of ``correlation_length``.

    ``anchored=True`` fits ``log C(r) = -r / xi`` through ``C(0) = 1`` (no free amplitude),
    unweighted, on every r of the window with ``log(floor + max(C, 0))``: a loss that explicit
    pre-training cannot game. Measured on 8x8: against the free fit the NCA learned a C(r) that
    rises after r = 1 ([1, 0.08, 0.21, 0.18], clamped to ``max_xi`` with zero gradient); against
    a C^2-weighted anchored fit, a period-2 pattern ([1, 0.01, 0.96, 0.15, 0.93]) whose low
    points weigh nothing. Both score a short xi here. A negative C(r) (anticorrelation) sits at
    ``log(floor)`` with zero gradient of its own; the other points of the window still move.

    Args:
        r: float tensor [R] of distances.
        c: float tensor [..., R] (any leading batch dims, e.g. one profile per replica).
        fit_min, fit_max: fit range in r; ``fit_max`` defaults to ``r.max() / 2`` (L/4 for a
            profile that runs to L/2).
        floor, max_xi, detach_weights: see ``correlation_length``.

    Returns:
        float tensor [...]: ``1/xi``, finite, at least ``1/max_xi``.
    """
    _check_fit_args(floor, max_xi)
    fit_max = float(r.max()) / 2.0 if fit_max is None else float(fit_max)
    kappa, _ = _fit(r, c, fit_min=float(fit_min), fit_max=fit_max, floor=floor, max_xi=max_xi,
                    detach_weights=detach_weights, anchored=anchored)
    return kappa


def _xi_from_fit(kappa: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
    kappa_safe = torch.where(has_points, kappa, torch.ones_like(kappa))
    return torch.where(has_points, 1.0 / kappa_safe, torch.zeros_like(kappa))


def correlation_length(
    x: torch.Tensor,
    *,
    fit_min: float = 1.0,
    fit_max: float | None = None,
    floor: float = 0.01,
    max_xi: float = _DEFAULT_MAX_XI,
    detach_weights: bool = True,
    **profile_kwargs,
) -> torch.Tensor:
    """Correlation length xi of a lattice record (thesis estimator), differentiable w.r.t. ``x``.

    ``C(r)`` from ``correlation_profile(x, **profile_kwargs)`` (channels averaged before the fit,
    never xi averaged), then a weighted log-linear least-squares fit of
    ``log C(r) = log A - r / xi`` over ``fit_min <= r <= fit_max`` (default ``min(H, W) / 4``)
    on the points where ``C(r) > floor``, with weights ``C(r)^2`` (the inverse variance of
    ``log C`` by the delta method). Closed form, no iteration. The same fit gives ``1 / xi``
    (the explicit-criticality loss) through :func:`fit_inverse_correlation_length`.

    With ``detach_weights=True`` (default, docs/criticality.md) the gradient holds the weights fixed
    at their current values: it is the exact gradient of the fit with frozen weights, not of the
    returned value itself (which also moves through the weights); the two differ by a few per
    cent. ``detach_weights=False`` gives the exact gradient.

    Edge cases, all finite and NaN-free in value and gradient:
    - one usable point r1: the line through ``C(0) = 1``, i.e. ``xi = -r1 / log C(r1)``;
    - no usable point (``C(fit_min) <= floor``: uncorrelated beyond ``fit_min``, dead or all-dead
      input): ``xi = 0`` with zero gradient (``1 / xi`` is then ``log(1 / floor) / max(fit_min, 1)``,
      the fastest decay the window resolves);
    - a flat or rising profile (e.g. a lattice oscillating as a whole): clamped at ``max_xi``,
      zero gradient there.

    Args:
        x: float tensor [T, C, H, W].
        **profile_kwargs: passed to ``correlation_profile`` (normalisation, remove_spatial_mean,
            max_r, eps).

    Returns:
        0-dim float tensor in ``[0, max_xi]``.
    """
    _check_fit_args(floor, max_xi)
    r, c = correlation_profile(x, **profile_kwargs)
    fit_max = min(x.shape[-2:]) / 4.0 if fit_max is None else float(fit_max)
    kappa, has_points = _fit(r, c, fit_min=float(fit_min), fit_max=fit_max, floor=floor, max_xi=max_xi,
                             detach_weights=detach_weights)
    return _xi_from_fit(kappa, has_points)


# --------------------------------------------------------------------------------------------
# 2D Ising model
# --------------------------------------------------------------------------------------------


def _checkerboard(size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    idx = torch.arange(size, device=device)
    even = ((idx[:, None] + idx[None, :]) % 2 == 0)
    return even, ~even


def _neighbour_sum(spins: torch.Tensor) -> torch.Tensor:
    return (spins.roll(1, -1) + spins.roll(-1, -1) + spins.roll(1, -2) + spins.roll(-1, -2))


def _initial_spins(
    temps: torch.Tensor, size: int, hot_start: bool | None, generator: torch.Generator
) -> torch.Tensor:
    replicas = temps.numel()
    device = temps.device
    hot = torch.rand(replicas, size, size, generator=generator, device=device) < 0.5
    random_spins = torch.where(hot, 1, -1).to(torch.int8)
    cold_spins = torch.ones(replicas, size, size, dtype=torch.int8, device=device)
    if hot_start is None:
        is_hot = (temps > ISING_TC)[:, None, None]
    else:
        is_hot = torch.full((replicas, 1, 1), bool(hot_start), device=device)
    return torch.where(is_hot, random_spins, cold_spins)


def _simulate(
    size: int,
    temps: torch.Tensor,
    *,
    equilibration_sweeps: int,
    record_sweeps: int,
    generator: torch.Generator,
    hot_start: bool | None,
    progress: Callable[[int], None] | None = None,
) -> torch.Tensor:
    """Vectorised 2D Ising model (J = 1, periodic L x L), checkerboard Metropolis.

    All replicas advance together, replica k at ``temps[k]``. One sweep updates the even, then
    the odd sublattice; one frame is recorded after every sweep of the recording phase. Runs on
    ``temps.device``; ``generator`` is the only source of randomness.

    Args:
        size: lattice side L (even); temps: float64 [replicas], positive.
        hot_start: see :func:`ising_study`.
        progress: called with 1 after every sweep.
    Returns:
        int8 record [record_sweeps, replicas, L, L] of +-1 spins.
    """
    device = temps.device
    spins = _initial_spins(temps, size, hot_start, generator).to(torch.float32)
    # exp(-dE / T) for dE = 2 s h, with s h in {-4, -2, 0, 2, 4}: index (s h + 4) / 2.
    local = torch.arange(-4, 5, 2, dtype=torch.float64, device=device)
    table = torch.exp(-2.0 * local[None, :] / temps[:, None]).to(torch.float32)  # [R, 5]
    masks = _checkerboard(size, device)
    record = torch.empty(record_sweeps, temps.numel(), size, size, dtype=torch.int8,
                         device=device)
    total = equilibration_sweeps + record_sweeps
    for sweep in range(total):
        for mask in masks:
            sh = spins * _neighbour_sum(spins)
            index = ((sh + 4.0) * 0.5).to(torch.int64)
            p_accept = torch.gather(table, 1, index.flatten(1)).view_as(spins)
            u = torch.rand(spins.shape, generator=generator, device=device)
            spins = torch.where(mask & (u < p_accept), -spins, spins)
        if sweep >= equilibration_sweeps:
            record[sweep - equilibration_sweeps] = spins.to(torch.int8)
        if progress is not None:
            progress(1)
    return record


def _replica_profiles(
    record: torch.Tensor, *, profile_kwargs: dict
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-replica C(r) of an int8 record [T, R, L, L], in channel chunks that bound memory."""
    t_len, n_rep, h, w = record.shape
    chunk = max(1, _PROFILE_CHUNK_ELEMENTS // (t_len * h * w))
    rs, cs, lives = None, [], []
    for start in range(0, n_rep, chunk):
        part = record[:, start:start + chunk].to(torch.float32)
        rs, c, live = _channel_profiles(part, **profile_kwargs)
        cs.append(c)
        lives.append(live)
    return rs, torch.cat(cs), torch.cat(lives)


def ising_study(
    L: int,
    temperatures: Sequence[float],
    *,
    replicas: int = 8,
    equilibration_sweeps: int = 1000,
    record_sweeps: int = 1000,
    seed: int = 0,
    hot_start: bool | None = None,
    fit_min: float = 1.0,
    fit_max: float | None = None,
    floor: float = 0.01,
    normalisation: str = "ratio",
    progress: ProgressCallback | None = None,
    device: str | torch.device = "cpu",
) -> tuple[list[dict], list[dict]]:
    """The 2D Ising scan: xi per (temperature, replica) and C(r) per temperature (Figs. 1-2 data).

    Every (temperature, replica) pair is one chain of one batched simulation (chunked only when
    the record would exceed a few hundred MB). Each replica's record is scored as a channel-less
    ``[T, 1, L, L]`` record with the thesis estimator (ratio normalisation, no spatial-mean
    removal, fit over ``1 <= r <= L/4``), exactly as ``correlation_length`` would score it.

    Args:
        L: lattice side (even).
        temperatures: the temperatures to scan.
        replicas: independent chains per temperature.
        equilibration_sweeps, record_sweeps: protocol (docs/criticality.md: 1000 + 1000 at L = 16).
        seed: seeds the one ``torch.Generator`` of the run.
        hot_start: True: random spins; False: all +1; None (default): cold below ``ISING_TC``,
            hot above, per replica (docs/criticality.md: the protocol that equilibrates fastest).
        fit_min, fit_max, floor, normalisation: estimator options (defaults: the thesis's).
        progress: called as ``progress(sweeps_done, sweeps_total)`` (sweeps over all chunks).
        device: where to simulate.

    Returns:
        scan rows ``{"L", "temperature", "replica", "xi"}`` (one per temperature and replica;
        take the median over replicas) and profile rows ``{"L", "temperature", "r", "c"}`` (C(r)
        averaged over the replicas of each temperature, one row per r).
    """
    if L < 2 or L % 2:
        raise ValueError(f"the checkerboard update needs an even L >= 2, got {L}")
    temps_list = [float(t) for t in temperatures]
    if not temps_list:
        raise ValueError("need at least one temperature")
    generator = torch.Generator(device=device)
    generator.manual_seed(int(seed))
    all_temps = torch.tensor(temps_list, dtype=torch.float64,
                             device=device).repeat_interleave(replicas)
    n_chains = all_temps.numel()
    per_chain_bytes = record_sweeps * L * L
    chunk = max(1, min(n_chains, _RECORD_CHUNK_BYTES // per_chain_bytes))
    total_sweeps = -(-n_chains // chunk) * (equilibration_sweeps + record_sweeps)
    done = [0]

    def tick(n: int) -> None:
        done[0] += n
        if progress is not None and (done[0] % 50 == 0 or done[0] == total_sweeps):
            progress(done[0], total_sweeps)

    profile_kwargs = dict(normalisation=normalisation, remove_spatial_mean=False, max_r=None,
                          eps=1e-6)
    r, profiles, lives = None, [], []
    for start in range(0, n_chains, chunk):
        temps = all_temps[start:start + chunk]
        record = _simulate(L, temps, equilibration_sweeps=equilibration_sweeps,
                           record_sweeps=record_sweeps, generator=generator,
                           hot_start=hot_start, progress=tick)
        r, c, live = _replica_profiles(record, profile_kwargs=profile_kwargs)
        profiles.append(c)
        lives.append(live)
    c_all = torch.cat(profiles)  # [n_chains, R]
    live_all = torch.cat(lives)
    fit_max_value = L / 4.0 if fit_max is None else float(fit_max)
    kappa, has_points = _fit(r, c_all, fit_min=float(fit_min), fit_max=fit_max_value,
                             floor=floor, max_xi=_DEFAULT_MAX_XI, detach_weights=True)
    xi = _xi_from_fit(kappa, has_points).cpu()

    scan_rows: list[dict] = []
    profile_rows: list[dict] = []
    for k, temperature in enumerate(temps_list):
        rows = slice(k * replicas, (k + 1) * replicas)
        for rep in range(replicas):
            scan_rows.append({"L": int(L), "temperature": temperature, "replica": rep,
                              "xi": float(xi[rows][rep])})
        mean_c = _mean_over_live(c_all[rows], live_all[rows]).cpu()
        for dist, value in zip(r.cpu().tolist(), mean_c.tolist(), strict=True):
            profile_rows.append({"L": int(L), "temperature": temperature, "r": dist,
                                 "c": value})
    return scan_rows, profile_rows
