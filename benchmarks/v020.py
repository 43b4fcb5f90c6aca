"""CODE_VERSION 0.2.0's DDQN learning step, frozen: the reference every step benchmark is a ratio to.

A copy of the code ``ncactl.nca`` and ``ncactl.ddqn`` ran for one learning step at 0.2.0 (the
NCA network, the ``pool`` regime, ``next_lattice: same``, MSE loss, norm clip), not imported from
the package, so the reference stays what it was while the package gets faster. Lattices are
``[B, P, C, H, W]``, stored cells-last ``[B, H, W, P, C]`` from 32 lattices up, every layer a
grouped convolution (P = 1: plain convs; P > 1: batched matmuls for the 1x1 layers), the input
cells clamped by ``x * keep + write`` before every step, the fire mask drawn step by step.

Only the benchmarks import this module; it reads parameters as a plain dict (``NCA.stacked()``)
and never changes them except through :func:`learning_step`'s optimiser.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

Params = dict[str, Tensor]


def _pointwise(y: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """Per-cell linear layer: y [B, P*I, H, W], weight [P, O, I], bias [P, O] -> [B, P*O, H, W]."""
    p, o, i = weight.shape
    if p == 1:
        return F.conv2d(y, weight.reshape(o, i, 1, 1), bias.reshape(o))
    b, _, h, w = y.shape
    columns = y.view(b, p, i, h * w).permute(1, 2, 0, 3).reshape(p, i, b * h * w)
    out = torch.baddbmm(bias.unsqueeze(-1), weight, columns)  # [P, O, B*H*W]
    return out.view(p, o, b, h * w).permute(2, 0, 1, 3).reshape(b, p * o, h, w)


def update_delta(params: Params, x: Tensor, spec) -> Tensor:
    """f(perceive(x)) for the learned perception, zero padding: x [B, P, C, H, W] -> [B, P, C_w, H, W]."""
    b, p, c, h, w = x.shape
    flat = x.reshape(b, p * c, h, w)
    kernel = params["perceive_w"]
    perceived = F.relu(F.conv2d(flat, kernel.reshape(p * kernel.shape[1], c, 3, 3),
                                params["perceive_b"].reshape(-1), padding=1, groups=p))
    hidden = F.relu(_pointwise(perceived, params["hidden_w"], params["hidden_b"]))
    delta = _pointwise(hidden, params["update_w"], params["update_b"])
    return delta.reshape(b, p, -1, h, w)


def post_process(params: Params, x: Tensor) -> Tensor:
    """Channel attention over channels 0..C-2, then the readout: x [B, P, C, H, W] -> [B, P, 1, H, W]."""
    b, p, c, h, w = x.shape
    info = x[:, :, :-1].reshape(b, p * (c - 1), h, w)
    squeezed = F.relu(_pointwise(info, params["squeeze_w"], params["squeeze_b"]))
    gate = torch.sigmoid(_pointwise(squeezed, params["expand_w"], params["expand_b"]))
    out = _pointwise(info * gate, params["readout_w"], params["readout_b"])
    return out.reshape(b, p, 1, h, w)


def input_vectors(params: Params, values: Tensor, slots: Tensor) -> Tensor:
    """The pre-process MLP of every input cell: values [B, P, K] -> [B, P, K, C-1]."""
    w1, b1 = params["pre_w1"][:, slots], params["pre_b1"][:, slots]
    h1 = F.relu(values.unsqueeze(-1) * w1[:, :, 0].unsqueeze(0) + b1.unsqueeze(0))
    h2 = F.relu(torch.einsum("bpke,pkef->bpkf", h1, params["pre_w2"][:, slots]) + params["pre_b2"][:, slots])
    return torch.einsum("bpke,pkef->bpkf", h2, params["pre_w3"][:, slots]) + params["pre_b3"][:, slots]


def clamp_inputs(x: Tensor, vectors: Tensor, positions: Tensor) -> tuple[Tensor, Tensor]:
    """(keep [B, 1, C, H*W], write [B, P, C, H*W]) so that ``x * keep + write`` clamps the input cells."""
    b, p, c, h, w = x.shape
    positions = positions.expand(b, -1)
    keep_info = torch.ones(b, 1, c - 1, h * w, dtype=x.dtype)
    keep_info = keep_info.scatter(3, positions[:, None, None, :].expand(b, 1, c - 1, -1), 0.0)
    keep = torch.cat([keep_info, torch.ones(b, 1, 1, h * w, dtype=x.dtype)], dim=2)
    index = positions[:, None, None, :].expand(b, p, c - 1, -1)
    write_info = torch.zeros(b, p, c - 1, h * w, dtype=x.dtype).scatter(3, index, vectors.transpose(2, 3))
    write = torch.cat([write_info, torch.zeros(b, p, 1, h * w, dtype=x.dtype)], dim=2)
    return keep, write


def run_steps(params: Params, x: Tensor, values: Tensor, positions: Tensor, slots: Tensor, spec,
              steps: int, generator: torch.Generator) -> Tensor:
    """``steps`` NCA steps (the new architecture) with the input cells clamped: x [B, P, C, H, W]."""
    b, p, c, h, w = x.shape
    if b >= 32:
        x = x.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)
    keep, write = clamp_inputs(x, input_vectors(params, values, slots), positions)

    def clamp(lattice: Tensor) -> Tensor:
        return (lattice.reshape(b, p, c, h * w) * keep + write).reshape(b, p, c, h, w)

    for _ in range(steps - 1):
        x = clamp(x)
        delta = update_delta(params, x, spec)
        delta = torch.cat([delta, torch.zeros(b, p, 1, h, w, dtype=x.dtype)], dim=2)
        fire = torch.rand(b, p, 1, h, w, generator=generator) < spec.fire_rate
        x = x + delta * fire
    x = clamp(x)
    return torch.cat([x[:, :, :-1], post_process(params, x)], dim=2)


def run_env_step(params: Params, x: Tensor, obs: Tensor, nca, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Clamp the observation, run N steps, read Q (direct readout): (lattices, Q [B, P, A])."""
    spec = nca.spec
    values = obs.repeat(1, 1, spec.input_repeat)
    slots = torch.arange(nca.n_obs).repeat(spec.input_repeat)
    cells = nca.input_cells
    positions = cells[..., 0] * spec.width + cells[..., 1]
    x = run_steps(params, x, values, positions, slots, spec, spec.steps, generator)
    outputs = nca.output_cells
    return x, x[:, :, -1, outputs[:, 0], outputs[:, 1]] * spec.q_scale


def bound_penalty(x: Tensor, spec) -> Tensor:
    overflow = x - x.clamp(-spec.bound, spec.bound)
    return spec.bound_weight * overflow.square().mean()


def td_targets(policy, target, lattices: Tensor, next_obs: Tensor, reward: Tensor, done: Tensor,
               gamma: float, n_lattices: int, generator: torch.Generator) -> Tensor:
    """Eq. 8 with policy and target stepped as a population of two: Q* [B]."""
    with torch.no_grad():
        both = {k: torch.stack([policy.params[k].detach(), target.params[k].detach()]) for k in policy.params}
        _, q = run_env_step(both, lattices.expand(-1, 2, -1, -1, -1), next_obs.expand(-1, 2, -1), policy, generator)
        greedy = q[:, 0].argmax(dim=-1, keepdim=True)
        q_next = q[:, 1].gather(1, greedy).view(-1, n_lattices).mean(dim=1)
        return reward + (1.0 - done) * gamma * q_next


def learning_step(policy, target, optimiser, pool, batch, d, spec, fire: torch.Generator) -> float:
    """One 0.2.0 learning step on a transition batch (obs, action, reward, next_obs, done); returns the TD loss.

    Samples B*N lattices from ``pool``, regresses Q_policy on eq. 8, clips, steps AdamW, moves the
    target by Polyak averaging and writes the lattices after s back to the pool.
    """
    obs, action, reward, next_obs, done = batch
    n = d.lattices
    index, x = pool.sample(d.batch * n, d.fresh_lattices)
    x = x.unsqueeze(1)
    stacked = {k: v.unsqueeze(0) for k, v in policy.params.items()}
    after_s, q = run_env_step(stacked, x, obs.repeat_interleave(n, 0).unsqueeze(1), policy, fire)
    q_taken = q[:, 0].gather(1, action.repeat_interleave(n).unsqueeze(1)).view(d.batch, n)
    q_star = td_targets(policy, target, x.detach(), next_obs.repeat_interleave(n, 0).unsqueeze(1),
                        reward, done, d.gamma, n, fire)
    td_loss = (q_taken - q_star.unsqueeze(1)).square().mean(dim=0).sum()
    loss = td_loss + bound_penalty(after_s, spec.nca)
    optimiser.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_([p for p in policy.parameters() if p.grad is not None], d.grad_clip)
    optimiser.step()
    with torch.no_grad():
        for name, param in target.params.items():
            param.lerp_(policy.params[name], d.tau)
    pool.put_back(index, after_s[:, 0])
    return float(td_loss.detach())


@torch.no_grad()
def validation(params: Params, nca, seeds, max_steps: int, generator: torch.Generator, env, scale) -> list[int]:
    """0.2.0's validation loop for one parameter set: E episodes in a batch, finished ones dropped.

    Args:
        seeds: int [E] reset seeds; env: a batched CartPole for E episodes (``ncactl.envs``);
        scale: observations [n, D] -> scaled float32 [n, D].
    Returns:
        the E episode lengths.
    """
    spec = nca.spec
    obs = env.reset(seeds)
    x = (torch.rand(len(seeds), spec.channels, spec.height, spec.width, generator=generator) * 2 - 1) * spec.init_range
    x = x.unsqueeze(1)
    running = torch.arange(len(seeds))
    actions = torch.zeros(len(seeds), dtype=torch.long).numpy()
    for _ in range(max_steps):
        scaled = torch.from_numpy(scale(obs[running.numpy()])).unsqueeze(1)
        x, q = run_env_step(params, x, scaled, nca, generator)
        actions[running.numpy()] = q[:, 0].argmax(dim=-1).numpy()
        obs, _, done = env.step(actions)
        if done.all():
            break
        keep = torch.from_numpy(~done[running.numpy()])
        if not keep.all():
            running, x = running[keep], x[keep]
    return env.length.tolist()
