"""Input reach: how much of the observation the output cells carry (a diagnostic; not in the thesis).

A controller can only act on what reaches the cells its actions are read from. :func:`input_reach`
drives fresh lattices with random scaled observations, U[-1, 1] per dimension, held for
``env_steps`` environment steps of N NCA steps each (fire mask as in control), then regresses the
output cells' information channels (channels 0..C-2, every output cell: (C-1) x A features) on the
observation by least squares. R^2 near 1: the observation is linearly readable where the actions
are read (a readout can be trained on it); near 0: the output cells are blind to the input, and no
training of the readout alone can help. With S samples, chance alone gives R^2 of about
``n_obs / S``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ncactl.nca import NCA, Params, run_env_step
from ncactl.pool import random_lattices


def r_squared(features: Tensor, inputs: Tensor) -> Tensor:
    """R^2 of the least-squares fit (with intercept) of each feature on the inputs.

    Args:
        features: [S, F]; inputs: [S, K].
    Returns:
        float64 [F]; a feature with no variance scores 0.
    """
    y, x = features.double(), inputs.double()
    y, x = y - y.mean(dim=0), x - x.mean(dim=0)  # centring takes the intercept
    # normal equations (K x K): deterministic to the last bit, unlike a LAPACK least-squares driver
    coef = torch.linalg.solve(x.T @ x, x.T @ y)
    residual = (y - x @ coef).var(dim=0)
    total = y.var(dim=0)
    return torch.where(total > 1e-12, 1 - residual / total.clamp_min(1e-12), torch.zeros_like(total))


@torch.no_grad()
def input_reach(params: Params, nca: NCA, generator: torch.Generator, *, samples: int = 512,
                env_steps: int = 2) -> dict[str, float]:
    """Linear readability of the observation at the output cells (module doc).

    Args:
        params: one parameter set (tensors [1, ...]).
    Returns:
        ``r2_median`` / ``r2_max`` over the output features of the fit on the whole observation;
        ``r2_obs<i>``: the best feature's R^2 on observation ``i`` alone; ``feature_std``: the
        features' mean standard deviation over samples.
    """
    obs = torch.rand(samples, 1, nca.n_obs, generator=generator) * 2 - 1
    x = random_lattices(samples, nca.spec, generator).view(samples, 1, *nca.spec_shape())
    for _ in range(env_steps):
        x, _ = run_env_step(params, x, obs, nca, generator)
    rows, cols = nca.output_cells[:, 0], nca.output_cells[:, 1]
    features = x[:, 0, :-1, rows, cols].reshape(samples, -1)  # [S, (C-1) * A]
    inputs = obs[:, 0]
    whole = r_squared(features, inputs)
    result = {"r2_median": float(whole.median()), "r2_max": float(whole.max()),
              "feature_std": float(features.std(dim=0).mean())}
    for i in range(nca.n_obs):
        result[f"r2_obs{i}"] = float(r_squared(features, inputs[:, i:i + 1]).max())
    return result
