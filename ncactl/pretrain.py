"""Pre-training: standard, implicit-criticality and explicit-criticality (docs/method.md section 3).

All three share the lattice pool and the bound penalty and run N NCA steps per training step:

- ``standard`` (Variengien): random inputs U[-1, 1] at the control task's input cells; the last
  channel at every output cell must equal ``target_scale`` x the mean of the inputs (MSE).
- ``implicit``: the same target, but every step draws new input positions anywhere on the lattice
  except the output cells (per lattice), so information has to cross the whole lattice.
- ``explicit``: random positions and inputs (redrawn every ``input_period`` NCA steps so the
  lattice is driven); after ``corr_warmup`` steps, ``corr_steps`` frames are recorded and the loss
  is ``1/xi`` of their dynamic correlation (section 6), plus the bound penalty. The post-process
  is not trained in this stage. Option (ours, ``explicit_task_weight`` > 0): the implicit loss,
  run on from the recorded lattices, is added with that weight and the post-process is trained,
  because ``1/xi`` alone teaches the NCA to shut its inputs out (``ncactl criticality reach``).
- ``explicit-target`` (ours): as ``explicit``, with the loss ``mean_r (C(r) - exp(-r / xi*))^2``,
  ``xi* = xi_target_fraction x min(H, W)``, in place of ``1/xi``.

An explicit method starts from a fresh NCA, or (``pretrain.start: implicit``, ours) from the
seed's implicit pre-training, which the protocol runs (or finds cached) first.

Every method logs its loss per step and the correlation length xi of the current NCA every
``xi_every`` steps, measured by one fixed protocol (:func:`measure_xi`) so the methods compare.
Whether a pre-training succeeded is judged on its weights afterwards (:mod:`ncactl.pretrain_success`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ncactl import criticality, records
from ncactl.nca import (
    NCA,
    Params,
    bound_penalty,
    build_nca,
    flat_index,
    read_outputs,
    run_steps,
)
from ncactl.pool import LatticePool, random_lattices
from ncactl.seeding import torch_generator
from ncactl.specs import PretrainSpec, RunSpec

POST_PROCESS_PARAMS = ("squeeze_w", "squeeze_b", "expand_w", "expand_b", "readout_w", "readout_b")


@dataclass
class PretrainResult:
    state: dict[str, Tensor]
    final_xi: float
    final_loss: float  # mean task loss over the last 50 steps (NaN without steps)
    nonfinite_replaced: int


def random_positions(batch: int, n_cells: int, nca: NCA, generator: torch.Generator) -> Tensor:
    """Distinct random input cells per lattice, never on an output cell: long [batch, n_cells]."""
    spec = nca.spec
    scores = torch.rand(batch, spec.height * spec.width, generator=generator)
    scores[:, flat_index(nca.output_cells, spec.width).cpu()] = 2.0
    return scores.argsort(dim=1)[:, :n_cells]


def driven_rollout(params: Params, nca: NCA, x: Tensor, spec: PretrainSpec, generator: torch.Generator,
                   fire: torch.Generator) -> tuple[Tensor, Tensor]:
    """Warm up, then record the information channels under random, redrawn inputs.

    Args:
        x: [B, 1, C, H, W].
    Returns:
        (final lattices [B, 1, C, H, W], frames [T, B*(C-1), H, W] with T = corr_steps).
    """
    batch, n_cells = x.shape[0], nca.n_obs * nca.spec.input_repeat
    slots = torch.arange(nca.n_obs).repeat(nca.spec.input_repeat)
    positions = random_positions(batch, n_cells, nca, generator)
    frames: list[Tensor] = []
    total, done = spec.corr_warmup + spec.corr_steps, 0
    while done < total:
        chunk = min(spec.input_period, total - done)
        values = (torch.rand(batch, 1, n_cells, generator=generator) * 2 - 1).to(x.device)
        record: list[Tensor] = []
        steps = chunk + 1 if nca.spec.post_process else chunk  # +1: the post-process step
        x = run_steps(params, x, values, positions, slots, nca.spec, steps, fire, record)
        frames.extend(record[:chunk])
        done += chunk
    stacked = torch.stack(frames[spec.corr_warmup:total])[:, :, 0, :-1]  # [T, B, C-1, H, W]
    t, b, c, h, w = stacked.shape
    return x, stacked.reshape(t, b * c, h, w)


@torch.no_grad()
def xi_record(params: Params, nca: NCA, spec: PretrainSpec, seed: int, lattices: int = 8) -> Tensor:
    """The frames of the fixed xi protocol (same lattices, masks, inputs at every call for a seed).

    Returns:
        [T, lattices*(C-1), H, W] with T = corr_steps (``driven_rollout``'s frames).
    """
    generator = torch_generator(seed, "xi")
    fire = torch.Generator().manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
    x = random_lattices(lattices, nca.spec, generator).unsqueeze(1).to(nca.input_cells.device)
    return driven_rollout(params, nca, x, spec, generator, fire)[1]


def xi_of(frames: Tensor, spec: PretrainSpec) -> float:
    """xi of recorded frames by the reference estimator (free amplitude, the spec's window)."""
    return float(criticality.correlation_length(frames, remove_spatial_mean=spec.remove_spatial_mean,
                                                fit_max=spec.fit_max, floor=spec.xi_floor))


def measure_xi(params: Params, nca: NCA, spec: PretrainSpec, seed: int, lattices: int = 8) -> float:
    """xi of the NCA's driven dynamics under one fixed protocol (:func:`xi_record`)."""
    return xi_of(xi_record(params, nca, spec, seed, lattices), spec)


def explicit_loss(frames: Tensor, spec: PretrainSpec, xi_target: float | None = None) -> Tensor:
    """``1/xi`` of the recorded frames [T, B*(C-1), H, W] (0-dim), or, with ``xi_target``, the
    mean over r >= 1 of ``(C(r) - exp(-r / xi_target))^2``.

    ``xi_target`` (method ``explicit-target``, ours) asks for the whole profile of a finite xi
    inside the lattice: ``1/xi`` only ever rewards a longer xi, up to a flat C(r) at the fit's cap,
    and a target on the fitted xi alone was met by a profile that rises after r = 1 (measured:
    anchored-fit xi 2.5, reference xi at the cap, C(1) - C(L/2) = -0.34).

    While no point of C(r) lies above the fit's floor (a fresh NCA is the identity, so only the
    clamped input cells move), ``1/xi`` is flat with zero gradient. The loss then falls back to
    ``kappa_none + 1 - C(1)``, which is larger than any fitted ``1/xi`` and pushes neighbouring
    cells to co-vary until the fit has points. This bootstrap is our addition (the thesis does not
    say how it left the flat start); it never acts once correlations exist.

    The fit is ``explicit_fit``: anchored at ``C(0) = 1`` by default. The free-amplitude fit is
    gamed: the NCA learns a C(r) that dips at r = 1 and rises after it (measured [1, 0.08, 0.21,
    0.18, 0.19]), which the free fit clamps to xi = 1000 with zero gradient. The logged xi
    (``measure_xi``) keeps the reference estimator, so the methods stay comparable.
    """
    r, c = criticality.correlation_profile(frames, remove_spatial_mean=spec.remove_spatial_mean)
    if xi_target is not None:
        return (c[1:] - torch.exp(-r[1:] / xi_target)).square().mean()
    kappa = criticality.fit_inverse_correlation_length(r, c, fit_max=spec.fit_max, floor=spec.xi_floor,
                                                       anchored=spec.explicit_fit == "anchored")
    if c[1].detach() <= spec.xi_floor:
        return kappa.detach() + 1.0 - c[1]
    return kappa


def mean_target_loss(params: Params, nca: NCA, x: Tensor, spec: PretrainSpec, positions: Tensor,
                     generator: torch.Generator, fire: torch.Generator) -> tuple[Tensor, Tensor]:
    """Standard / implicit loss: MSE of every output cell against the scaled input mean.

    Returns:
        (task loss 0-dim, final lattices [B, 1, C, H, W]).
    """
    n_cells = positions.shape[-1]
    values = (torch.rand(x.shape[0], 1, n_cells, generator=generator) * 2 - 1).to(x.device)
    slots = torch.arange(nca.n_obs).repeat(nca.spec.input_repeat)
    x = run_steps(params, x, values, positions, slots, nca.spec, nca.spec.steps, fire)
    target = spec.target_scale * values.mean(dim=-1, keepdim=True)
    return F.mse_loss(read_outputs(x, nca.output_cells), target.expand(-1, -1, nca.n_actions)), x


def pretrain(spec: RunSpec, seed: int, log: records.Log = records.no_log,
             progress: records.Progress = records.no_progress, device: str = "cpu",
             start: dict[str, Tensor] | None = None) -> PretrainResult:
    """Pre-train an NCA with ``spec.pretrain.method``; return its weights (on the CPU) and xi.

    The NCA starts fresh (the seed's ``init`` stream), or from ``start``'s weights (one network's
    tensors: ``pretrain.start: implicit``, the implicit stage). It and its lattices live on
    ``device``; every random draw is made on the CPU.
    """
    p, nspec = spec.pretrain, spec.nca
    nca = build_nca(spec, seed, start).to(device)
    pool = LatticePool(p.pool_size, nspec, torch_generator(seed, "lattice"), device)
    inputs, fire = torch_generator(seed, "inputs"), torch_generator(seed, "fire")
    trained = [param for name, param in nca.params.items()
               if not (p.explicit and p.explicit_task_weight == 0 and name in POST_PROCESS_PARAMS)]
    optimiser = torch.optim.Adam(trained, lr=p.lr)
    fixed_positions = flat_index(nca.input_cells, nspec.width)
    xi_target = p.xi_target_fraction * min(nspec.height, nspec.width) if p.method == "explicit-target" else None
    xi = measure_xi(nca.stacked(), nca, p, seed)
    log(0, {records.PRETRAIN_XI: xi})
    task_losses: list[float] = []
    for step in range(1, p.steps + 1):
        index, lattices = pool.sample(p.batch, p.fresh_per_batch)
        x = lattices.unsqueeze(1)
        params = nca.stacked()
        if p.explicit:
            x, frames = driven_rollout(params, nca, x, p, inputs, fire)
            task = explicit_loss(frames, p, xi_target)
            penalty = bound_penalty(frames, nspec)
            if p.explicit_task_weight > 0:
                positions = random_positions(p.batch, fixed_positions.numel(), nca, inputs)
                mean_task, x = mean_target_loss(params, nca, x, p, positions, inputs, fire)
                task = task + p.explicit_task_weight * mean_task
                penalty = penalty + bound_penalty(x, nspec)
        else:
            positions = (fixed_positions if p.method == "standard"
                         else random_positions(p.batch, fixed_positions.numel(), nca, inputs))
            task, x = mean_target_loss(params, nca, x, p, positions, inputs, fire)
            penalty = bound_penalty(x, nspec)
        loss = task + penalty
        if not torch.isfinite(loss):
            raise records.TrainingDiverged(f"pre-training loss became {float(loss.detach())} at step {step}")
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        pool.put_back(index, x[:, 0])
        values = {records.PRETRAIN_LOSS: float(loss.detach()), records.PRETRAIN_TASK_LOSS: float(task.detach()),
                  records.PRETRAIN_BOUND: float(penalty.detach())}
        if step % p.xi_every == 0 or step == p.steps:
            xi = measure_xi(nca.stacked(), nca, p, seed)
            values[records.PRETRAIN_XI] = xi
        task_losses.append(values[records.PRETRAIN_TASK_LOSS])
        log(step, values)
        progress(step, p.steps)
    final_loss = sum(task_losses[-50:]) / len(task_losses[-50:]) if task_losses else float("nan")
    return PretrainResult(nca.snapshot(), xi, final_loss, pool.nonfinite_replaced)

