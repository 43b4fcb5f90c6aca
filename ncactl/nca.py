"""The neural cellular automaton: shared core, old and new architectures, I/O cells (the lattice pool: ncactl.pool).

docs/method.md sections 1-2. A lattice of H x W cells with C float channels is updated residually and
synchronously, ``x <- x + m * f(perceive(x))``, with a per-cell Bernoulli fire mask ``m`` and a
zero-initialised last layer, so a fresh NCA is the identity. Channels 0..C-2 carry information;
the last channel is the output channel, read at the output cells.

The forward pass is written once, as functions of a parameter dict whose tensors carry a leading
*population* dimension P (P = 1 for a single NCA). Every layer is a grouped convolution with
``groups=P``, so a whole ES population, each with its own weights, steps in one call. Lattices
of a population are laid out ``[B, P, C, H, W]``: B lattices (episodes, lattice configurations)
for each of the P parameter sets.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ncactl import cells
from ncactl.env_facts import env_info
from ncactl.layout import io_layout
from ncactl.seeding import RandomSource, torch_generator, uniform, uniform_steps
from ncactl.specs import NCASpec, RunSpec

Params = dict[str, Tensor]


# ----------------------------------------------------------------------------- shapes and sizes

def _layer_shapes(spec: NCASpec, n_slots: int, perception_width: int, hidden_width: int) -> dict[str, tuple]:
    """Shapes of every trainable tensor of one NCA (no population dimension)."""
    c = spec.channels
    info = c - 1
    shapes: dict[str, tuple] = {}
    if spec.perception == "learned":
        shapes["perceive_w"] = (perception_width, c, 3, 3)
        shapes["perceive_b"] = (perception_width,)
        perceived = perception_width
    else:
        perceived = 4 * c
    shapes["hidden_w"] = (hidden_width, perceived)
    shapes["hidden_b"] = (hidden_width,)
    written = info if spec.post_process else c
    shapes["update_w"] = (written, hidden_width)
    shapes["update_b"] = (written,)
    if spec.pre_process:
        e = spec.pre_process_width
        shapes.update(pre_w1=(n_slots, 1, e), pre_b1=(n_slots, e), pre_w2=(n_slots, e, e),
                      pre_b2=(n_slots, e), pre_w3=(n_slots, e, info), pre_b3=(n_slots, info))
    if spec.post_process:
        squeezed = max(1, info // spec.attention_reduction)
        shapes.update(squeeze_w=(squeezed, info), squeeze_b=(squeezed,), expand_w=(info, squeezed),
                      expand_b=(info,), readout_w=(1, info), readout_b=(1,))
    return shapes


def _count(shapes: dict[str, tuple]) -> int:
    return sum(math.prod(shape) for shape in shapes.values())


def core_widths(spec: NCASpec, n_slots: int) -> tuple[int, int]:
    """Perception and hidden widths, widened when a part is off to match the full new model's size.

    The thesis insists that differences between variants must not come from model size: with
    ``match_parameters`` the core of a variant without pre- or post-process grows by the same
    number of units in both layers until it is as large as the full new architecture.
    """
    base = (spec.perception_width, spec.hidden_width)
    if not spec.match_parameters or (spec.pre_process and spec.post_process):
        return base
    full = spec.model_copy(update=dict(pre_process=True, post_process=True))
    target = _count(_layer_shapes(full, n_slots, *base))
    best, best_gap = base, abs(_count(_layer_shapes(spec, n_slots, *base)) - target)
    for extra in range(1, 4 * max(base)):
        widths = (base[0] + extra, base[1] + extra)
        count = _count(_layer_shapes(spec, n_slots, *widths))
        if abs(count - target) < best_gap:
            best, best_gap = widths, abs(count - target)
        if count > target:
            break
    return best


def mlp_shapes(spec: NCASpec, n_obs: int, n_actions: int) -> dict[str, tuple]:
    """Shapes of the MLP control: observation -> mlp_width -> mlp_width -> actions (weights [O, I])."""
    width = spec.mlp_width
    return {"mlp_w1": (width, n_obs), "mlp_b1": (width,), "mlp_w2": (width, width), "mlp_b2": (width,),
            "mlp_w3": (n_actions, width), "mlp_b3": (n_actions,)}


def parameter_count(spec: NCASpec, n_slots: int, n_actions: int = 2) -> int:
    """Number of trainable parameters of the network with ``n_slots`` observation slots.

    ``n_actions`` matters only for the mlp network (the NCA reads actions off cells, not weights).
    """
    if spec.network == "mlp":
        return _count(mlp_shapes(spec, n_slots, n_actions))
    return _count(_layer_shapes(spec, n_slots, *core_widths(spec, n_slots)))


# ----------------------------------------------------------------------------- I/O cells

def io_cells(spec: NCASpec, n_obs: int, n_actions: int) -> tuple[Tensor, Tensor]:
    """Fixed input and output cell positions of a control task.

    See :func:`ncactl.layout.io_layout` for the placement.

    Returns:
        inputs: long [n_obs * input_repeat, 2] (row, col); cell k feeds observation k % n_obs.
        outputs: long [n_actions, 2] (row, col); cell a gives the Q-value of action a.
    """
    inputs, outputs = io_layout(spec.height, spec.width, n_obs, n_actions, spec.input_repeat)
    return torch.tensor(inputs, dtype=torch.long), torch.tensor(outputs, dtype=torch.long)


def flat_index(cells: Tensor, width: int) -> Tensor:
    """(row, col) pairs [..., 2] -> flat positions [...] of an H x W lattice."""
    return cells[..., 0] * width + cells[..., 1]


# ----------------------------------------------------------------------------- parameters

def init_params(spec: NCASpec, n_slots: int, generator: torch.Generator) -> Params:
    """Fresh parameters of one NCA: weights U(+-1/sqrt(fan_in)); biases and the update's last layer zero.

    The zero last layer of the update makes a fresh NCA the identity (Mordvintsev). The readout
    of the post-process is random like every other weight: explicit pre-training does not train
    the post-process, and a zero readout would hand the ES a controller whose actions never
    depend on the lattice (every Q equal, argmax constant).
    """
    shapes = _layer_shapes(spec, n_slots, *core_widths(spec, n_slots))
    params = {}
    for name, shape in shapes.items():
        if name.startswith("update_") or "_b" in name:
            params[name] = torch.zeros(shape)  # zero biases (Keras's default) keep no gate dead at init
            continue
        weight = shapes[name.replace("_b", "_w")]
        fan_in = math.prod(weight[1:]) if not name.startswith("pre_") else weight[1]
        bound = 1.0 / math.sqrt(fan_in)
        params[name] = (torch.rand(shape, generator=generator) * 2 - 1) * bound
    return params


def init_mlp_params(spec: NCASpec, n_obs: int, n_actions: int, generator: torch.Generator) -> Params:
    """Fresh MLP control parameters: weights and biases U(+-1/sqrt(fan_in)) (torch's Linear default)."""
    shapes = mlp_shapes(spec, n_obs, n_actions)
    params = {}
    for name, shape in shapes.items():
        fan_in = shapes[name.replace("_b", "_w")][1]
        params[name] = (torch.rand(shape, generator=generator) * 2 - 1) / math.sqrt(fan_in)
    return params


def _sobel_bank(channels: int) -> Tensor:
    """Fixed identity, Sobel-x, Sobel-y and Laplacian filters per channel: [4C, 1, 3, 3]."""
    identity = torch.zeros(3, 3)
    identity[1, 1] = 1.0
    sobel_x = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8
    laplace = torch.tensor([[1.0, 2.0, 1.0], [2.0, -12.0, 2.0], [1.0, 2.0, 1.0]]) / 16
    bank = torch.stack([identity, sobel_x, sobel_x.T, laplace])
    return bank.repeat(channels, 1, 1).unsqueeze(1)


class NCA(nn.Module):
    """One NCA's trainable parameters plus its architecture spec and I/O cells.

    The forward computation lives in :func:`run_env_step` / :func:`run_steps`; this module only
    owns the parameters (``stacked()`` gives them with a population dimension of 1).

    With ``spec.network == "mlp"`` the same object holds the MLP control instead: it still has a
    lattice shape (so pools, replay and validation run unchanged), but :func:`run_env_step`
    passes the lattice through untouched and reads Q from the MLP of the observation.
    """

    def __init__(self, spec: NCASpec, n_obs: int, n_actions: int, generator: torch.Generator):
        super().__init__()
        self.spec = spec
        self.n_obs = n_obs
        self.n_actions = n_actions
        inputs, outputs = io_cells(spec, n_obs, n_actions)
        self.register_buffer("input_cells", inputs, persistent=False)
        self.register_buffer("output_cells", outputs, persistent=False)
        fresh = (init_mlp_params(spec, n_obs, n_actions, generator) if spec.network == "mlp"
                 else init_params(spec, n_obs, generator))
        self.params = nn.ParameterDict({k: nn.Parameter(v) for k, v in fresh.items()})

    def stacked(self) -> Params:
        """Parameters with a leading population dimension of 1 (gradients flow through)."""
        return {name: p.unsqueeze(0) for name, p in self.params.items()}

    def spec_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of this NCA's lattice."""
        return self.spec.channels, self.spec.height, self.spec.width

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.params.values())

    def snapshot(self) -> Params:
        """The weights as they are now: detached CPU copies, no population dimension."""
        return {name: p.detach().cpu().clone() for name, p in self.params.items()}


def build_nca(spec: RunSpec, seed: int, state: Params | None = None) -> NCA:
    """The run's network (NCA or mlp control) sized for its environment, on the CPU.

    Args:
        spec: the run; ``spec.nca`` and ``spec.env.id`` decide the shapes.
        seed: the run seed; the weights are drawn from its ``init`` stream.
        state: one network's tensors (no population dimension) to load instead, or None.
    """
    info = env_info(spec.env.id)
    nca = NCA(spec.nca, info.obs_dim, info.n_actions, torch_generator(seed, "init"))
    if state is not None:
        nca.params.load_state_dict(state)
    return nca


def stack_params(members: list[Params]) -> Params:
    """Stack P single-NCA parameter dicts into one population dict (tensors [P, ...])."""
    return {name: torch.stack([m[name] for m in members]) for name in members[0]}


# ----------------------------------------------------------------------------- forward
#
# Two layouts of the same logical lattices [B, P, C, H, W] (``run_steps``'s ``layout``):
#
# - "auto", the 0.2.0 numbers, used by training and pre-training: from 32 lattices the memory is
#   cells-last, [B, H, W, P, C], so the [B, P*C, H, W] views the 3x3 convs see are channels_last
#   (oneDNN runs them 1.2-1.5x faster, benchmarks/nca_step.py) and the per-cell layers are
#   matmuls on the cells' rows (ncactl.cells); below 32 lattices the memory stays contiguous.
# - "cells": cells-last at any batch, every layer a channels_last conv or its matmul form, whose
#   numbers for a lattice do not depend on the batch or population around it. Evaluation uses it
#   (an episode scores the same alone or in any batch, bit for bit on Intel CPUs; on an AMD EPYC
#   only up to float32 rounding, MKL and oneDNN taking other paths there), and small batches run the
#   perception as an im2col matmul, 2x faster than oneDNN there.

CELLS_LAST_FROM = 32
"""With ``layout="auto"``, batches of at least this many lattices are laid out cells-last."""


def cells_last(x: Tensor) -> Tensor:
    """The same lattices [B, P, C, H, W] stored as [B, H, W, P, C] (channels innermost)."""
    return x.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)


def _is_cells_last(x: Tensor) -> bool:
    return x.permute(0, 3, 4, 1, 2).is_contiguous()


def _pointwise(y: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """Per-cell linear layer for every population member.

    Args:
        y: [B, P*I, H, W]; weight: [P, O, I]; bias: [P, O].
    Returns:
        [B, P*O, H, W].
    """
    p, o, i = weight.shape
    if p == 1:
        return F.conv2d(y, weight.reshape(o, i, 1, 1), bias.reshape(o))
    # A grouped 1x1 conv runs group by group on CPU; one batched matmul is 2-4x faster.
    b, _, h, w = y.shape
    columns = y.view(b, p, i, h * w).permute(1, 2, 0, 3).reshape(p, i, b * h * w)
    out = torch.baddbmm(bias.unsqueeze(-1), weight, columns)  # [P, O, B*H*W]
    return out.view(p, o, b, h * w).permute(2, 0, 1, 3).reshape(b, p * o, h, w)


def _perceive(params: Params, x: Tensor, spec: NCASpec) -> Tensor:
    """The perception of every cell as a conv: x [B, P, C, H, W] -> [B, P*F, H, W] (learned: ReLU'd)."""
    b, p, c, h, w = x.shape
    flat = x.reshape(b, p * c, h, w)
    if spec.boundary == "circular":
        flat, padding = F.pad(flat, (1, 1, 1, 1), mode="circular"), 0
    else:
        padding = 1
    if spec.perception == "learned":
        kernel = params["perceive_w"]
        return F.conv2d(flat, kernel.reshape(p * kernel.shape[1], c, 3, 3), params["perceive_b"].reshape(-1),
                        padding=padding, groups=p).relu_()
    bank = _sobel_bank(c).to(x).repeat(p, 1, 1, 1)
    return F.conv2d(flat, bank, padding=padding, groups=p * c)


def _rows(y: Tensor) -> Tensor:
    """The cells' rows of a channels_last [B, K, H, W]: a [B*H*W, K] view."""
    b, k, h, w = y.shape
    return y.permute(0, 2, 3, 1).reshape(b * h * w, k)


def inference_delta(params: Params, spec: NCASpec, shape: tuple[int, ...]) -> Callable[[Tensor], Tensor]:
    """f for cells-last lattices of ``shape`` (B, P, C, H, W) outside autograd, weights laid out once.

    Below ``CELLS_LAST_FROM`` lattices the learned perception (zero padding) is the im2col matmul,
    otherwise the channels_last conv; the per-cell layers are matmuls on the rows
    (:mod:`ncactl.cells`). The same numbers as :func:`update_delta` on the same lattices.

    Returns:
        ``delta(x [B, P, C, H, W]) -> dx [B, P, C_w, H, W]``, memory [B, H, W, P, C_w].
    """
    b, p, _, h, w = shape
    hidden = cells.PerMember(params["hidden_w"], params["hidden_b"])
    update = cells.PerMember(params["update_w"], params["update_b"])
    if spec.perception == "learned" and spec.boundary != "circular" and b < CELLS_LAST_FROM:
        im2col = cells.Im2colPerception(params["perceive_w"], params["perceive_b"])

        def perceive(x: Tensor) -> Tensor:
            return im2col(x.permute(0, 3, 4, 1, 2))
    else:
        def perceive(x: Tensor) -> Tensor:
            return _rows(_perceive(params, x, spec)).view(b * h * w, p, -1)

    def delta(x: Tensor) -> Tensor:
        rows = update(hidden(perceive(x), relu=True), relu=False)  # [B*H*W, P, C_w]
        return rows.view(b, h, w, p, -1).permute(0, 3, 4, 1, 2)

    return delta


def update_delta(params: Params, x: Tensor, spec: NCASpec) -> Tensor:
    """f(perceive(x)) for every lattice and population member.

    On cells-last lattices the per-cell layers are matmuls on the cells' rows (:mod:`ncactl.cells`;
    under autograd for P = 1, with the 1x1 convs' gradients); elsewhere 1x1 convs (P = 1) or
    batched matmuls.

    Args:
        x: [B, P, C, H, W].
    Returns:
        dx: [B, P, C_w, H, W] with C_w = C - 1 (post-process on) or C (its update layer's rows).
    """
    b, p, _, h, w = x.shape
    cells_last_x = _is_cells_last(x)
    if cells_last_x and not cells.needs_grad(x, *params.values()):
        return inference_delta(params, spec, x.shape)(x)
    perceived = _perceive(params, x, spec)
    if cells_last_x and p == 1:  # the training step: autograd-capable matmuls with the convs' gradients
        shape = (b, h, w)
        hidden = cells.cell_linear(_rows(perceived), params["hidden_w"][0], params["hidden_b"][0], shape, relu=True)
        delta = cells.cell_linear(hidden, params["update_w"][0], params["update_b"][0], shape, relu=False)
        return delta.view(b, h, w, 1, -1).permute(0, 3, 4, 1, 2)
    hidden = _pointwise(perceived, params["hidden_w"], params["hidden_b"]).relu_()
    delta = _pointwise(hidden, params["update_w"], params["update_b"])
    return delta.reshape(b, p, -1, h, w)


def post_process(params: Params, x: Tensor, rows: bool = False) -> Tensor:
    """Per-cell channel attention over channels 0..C-2, then a 1x1 conv to the output channel.

    Args:
        x: [B, P, C, H, W].
        rows: cells-last ``x`` outside autograd: the layers as matmuls on the cells' rows (the
            ``"cells"`` layout's numbers); otherwise 1x1 convs on a contiguous copy (0.2.0's).
    Returns:
        the new output channel, [B, P, 1, H, W].
    """
    b, p, c, h, w = x.shape
    if rows:
        info = x.permute(0, 3, 4, 1, 2).reshape(b * h * w, p, c)[..., :-1]  # a view: [B*H*W, P, C-1]
        squeezed = cells.PerMember(params["squeeze_w"], params["squeeze_b"])(info, relu=True)
        gate = torch.sigmoid(cells.PerMember(params["expand_w"], params["expand_b"])(squeezed, relu=False))
        out = cells.PerMember(params["readout_w"], params["readout_b"])(info * gate, relu=False)
        return out.view(b, h, w, p, 1).permute(0, 3, 4, 1, 2)
    info = x[:, :, :-1].reshape(b, p * (c - 1), h, w)
    squeezed = F.relu(_pointwise(info, params["squeeze_w"], params["squeeze_b"]))
    gate = torch.sigmoid(_pointwise(squeezed, params["expand_w"], params["expand_b"]))
    out = _pointwise(info * gate, params["readout_w"], params["readout_b"])
    return out.reshape(b, p, 1, h, w)


def input_vectors(params: Params, values: Tensor, spec: NCASpec, slots: Tensor,
                  batch_independent: bool = False) -> Tensor:
    """What each input cell holds in channels 0..C-2.

    New architecture: the slot's pre-process MLP (1 -> e -> e -> C-1) of the cell's scalar.
    Old architecture: the raw scalar in channel 0 and 1 (an input marker) in channels 1..C-2.

    Args:
        values: [B, P, K] scalar per input cell; slots: long [K], the observation slot of each cell.
        batch_independent: sum the layers' products by an explicit reduction instead of a matmul,
            whose kernel (and summation order) changes with the number of rows: each lattice's
            vectors then do not depend on the batch around it (the ``"cells"`` layout).
    Returns:
        [B, P, K, C-1].
    """
    if not spec.pre_process:
        marker = values.new_ones(*values.shape, spec.channels - 2)
        return torch.cat([values.unsqueeze(-1), marker], dim=-1)

    def layer(h: Tensor, weight: Tensor) -> Tensor:  # [B, P, K, e] x [P, K, e, f] -> [B, P, K, f]
        if batch_independent:
            return (h.unsqueeze(-1) * weight).sum(dim=-2)
        return torch.einsum("bpke,pkef->bpkf", h, weight)

    w1, b1 = params["pre_w1"][:, slots], params["pre_b1"][:, slots]  # [P, K, 1, e], [P, K, e]
    h1 = F.relu(values.unsqueeze(-1) * w1[:, :, 0].unsqueeze(0) + b1.unsqueeze(0))
    h2 = F.relu(layer(h1, params["pre_w2"][:, slots]) + params["pre_b2"][:, slots])
    return layer(h2, params["pre_w3"][:, slots]) + params["pre_b3"][:, slots]


def clamp_inputs(x: Tensor, vectors: Tensor, positions: Tensor) -> tuple[Tensor, Tensor]:
    """Precompute the (keep, write) pair that clamps input cells: ``x * keep + write``.

    Args:
        x: [B, P, C, H, W]; vectors: [B, P, K, C-1]; positions: long [K] or [B, K] flat cells.
    Returns:
        keep: [B, 1, C, H*W] (0 on channels 0..C-2 of input cells); write: [B, P, C, H*W].
    """
    b, p, c, h, w = x.shape
    positions = positions.to(x.device)
    if positions.dim() == 1:
        positions = positions.expand(b, -1)
    keep_info = x.new_ones(b, 1, c - 1, h * w)
    keep_info = keep_info.scatter(3, positions[:, None, None, :].expand(b, 1, c - 1, -1), 0.0)
    keep = torch.cat([keep_info, x.new_ones(b, 1, 1, h * w)], dim=2)
    index = positions[:, None, None, :].expand(b, p, c - 1, -1)
    write_info = x.new_zeros(b, p, c - 1, h * w).scatter(3, index, vectors.transpose(2, 3))
    write = torch.cat([write_info, x.new_zeros(b, p, 1, h * w)], dim=2)
    return keep, write


def _f_params(params: Params, spec: NCASpec) -> Params:
    """The parameters f runs with: with the post-process, a zero row appended to the update layer,
    so f writes all C channels, the output channel's update exactly zero (the same numbers as
    concatenating a zero dx)."""
    if not spec.post_process:
        return params
    weight, bias = params["update_w"], params["update_b"]
    p, _, i = weight.shape
    return {**params, "update_w": torch.cat([weight, weight.new_zeros(p, 1, i)], dim=1),
            "update_b": torch.cat([bias, bias.new_zeros(p, 1)], dim=1)}


def run_steps(params: Params, x: Tensor, values: Tensor, positions: Tensor, slots: Tensor,
              spec: NCASpec, steps: int, generator: RandomSource,
              record: list[Tensor] | None = None, update_noise: float = 0.0, layout: str = "auto") -> Tensor:
    """Run ``steps`` NCA steps with the input cells clamped to ``values``.

    With the post-process, the first ``steps - 1`` steps apply f to channels 0..C-2 and the last
    step recomputes the output channel; without it, f writes all C channels on every step.

    The clamp ``x * keep + write`` is applied once: afterwards the update mask is zero on the
    clamped entries, so they keep their value, which is what clamping before every step gives
    (bit for bit). The fire masks of all steps are drawn in one call, the same numbers in the
    same order as one draw per step (:func:`ncactl.seeding.uniform_steps`). With ``record`` or
    ``update_noise`` the steps run one by one as written in docs/method.md: a recorded lattice shows
    the input cells as updated before the next clamp, and the noise draws interleave with the masks.

    Args:
        x: [B, P, C, H, W] lattices; values: [B, P, K] input scalars; positions: long [K] or
            [B, K] flat input cells; slots: long [K]; generator: fire-mask stream (a torch
            generator, or ``seeding.EpisodeStreams`` of the B * P lattices' episodes).
        record: if given, the lattice after every step is appended ([B, P, C, H, W] each).
        update_noise: amplitude of U(-a, a) noise added to every update before the fire mask
            (Variengien's noisy update, a robustness condition).
        layout: "auto" (0.2.0's numbers) or "cells" (batch-independent numbers; see above).
    Returns:
        the lattices after the steps, [B, P, C, H, W].
    """
    b, p, c, h, w = x.shape
    if layout not in ("auto", "cells"):
        raise ValueError(f"layout must be 'auto' or 'cells', got {layout!r}")
    if layout == "cells" or b >= CELLS_LAST_FROM:
        x = cells_last(x)
    keep, write = clamp_inputs(x, input_vectors(params, values, spec, slots, layout == "cells"), positions)

    def clamp(lattice: Tensor) -> Tensor:
        return (lattice.reshape(b, p, c, h * w) * keep + write).reshape(b, p, c, h, w)

    f_steps = steps - 1 if spec.post_process else steps
    grad = cells.needs_grad(x, values, *params.values())
    if not grad and _is_cells_last(x):
        f = inference_delta(_f_params(params, spec), spec, x.shape)
    else:
        # Under autograd the zero row is appended per step, so each step's gradient reaches the
        # update layer on its own and the steps' gradients are summed in 0.2.0's order.
        def f(lattice: Tensor) -> Tensor:
            return update_delta(_f_params(params, spec), lattice, spec)
    if record is None and not update_noise:
        x = clamp(x)
        # keep [B, 1, C, H*W] is 0 on the clamped entries. With the post-process the output
        # channel's update is zero, so the mask can be per cell; without it the last step's
        # update reaches the input cells too, as the unclamped result of 0.2.0's last step did.
        held = keep[:, :, :1] if spec.post_process else keep
        # drawn on the CPU (the generator's device) and moved: the same streams on every device
        fire = uniform_steps(f_steps, (b, p, 1, h * w), generator).to(x.device) < spec.fire_rate  # [T, B, P, 1, H*W]
        masks = fire * held
        if not spec.post_process:
            masks[-1] = fire[-1]
        for mask in masks.view(f_steps, b, p, -1, h, w):
            delta = f(x)
            x = torch.addcmul(x, delta, mask) if grad else x.addcmul_(delta, mask)
    else:
        for _ in range(f_steps):
            x = clamp(x)
            delta = f(x)
            if update_noise:
                delta = delta + update_noise * (uniform(delta.shape, generator).to(x.device) * 2 - 1)
            fire = uniform((b, p, 1, h, w), generator).to(x.device) < spec.fire_rate
            x = torch.addcmul(x, delta, fire.to(x.dtype))
            if record is not None:
                record.append(x)
        if spec.post_process:
            x = clamp(x)
    if spec.post_process:
        x = torch.cat([x[:, :, :-1], post_process(params, x, rows=layout == "cells" and not grad)], dim=2)
        if record is not None:
            record.append(x)
    return x


def read_outputs(x: Tensor, outputs: Tensor) -> Tensor:
    """The last channel at the output cells: [B, P, C, H, W] -> [B, P, A]."""
    return x[:, :, -1, outputs[:, 0], outputs[:, 1]]


def run_env_step(params: Params, x: Tensor, obs: Tensor, nca: NCA, generator: RandomSource,
                 update_noise: float = 0.0, layout: str = "auto") -> tuple[Tensor, Tensor]:
    """One environment step of the controller: clamp the observation, run N steps, read Q.

    Args:
        x: [B, P, C, H, W]; obs: [B, P, n_obs] scaled observations; layout: as in :func:`run_steps`.
    Returns:
        (lattices [B, P, C, H, W], Q-values / action scores [B, P, n_actions]).
    """
    obs = obs.to(x.device)
    if nca.spec.network == "mlp":
        return x, mlp_q_values(params, obs)
    repeat = nca.spec.input_repeat
    values = obs.repeat(1, 1, repeat)
    slots = torch.arange(nca.n_obs).repeat(repeat)
    positions = flat_index(nca.input_cells, nca.spec.width)
    x = run_steps(params, x, values, positions, slots, nca.spec, nca.spec.steps, generator,
                  update_noise=update_noise, layout=layout)
    return x, q_values(read_outputs(x, nca.output_cells), nca.spec)


def q_values(outputs: Tensor, spec: NCASpec) -> Tensor:
    """Q-values from the output cells [..., A] under ``spec.q_readout`` (same shape)."""
    if spec.q_readout == "direct":
        return outputs * spec.q_scale
    value = outputs.mean(dim=-1, keepdim=True)
    return value * spec.q_scale + (outputs - value) * spec.advantage_scale


def mlp_q_values(params: Params, obs: Tensor) -> Tensor:
    """Q-values of the MLP control for every population member.

    Args:
        params: mlp_* tensors with a population dimension, weights [P, O, I], biases [P, O];
        obs: [B, P, n_obs] scaled observations.
    Returns:
        [B, P, n_actions].
    """
    h = obs
    for layer in (1, 2, 3):
        h = torch.einsum("bpi,poi->bpo", h, params[f"mlp_w{layer}"]) + params[f"mlp_b{layer}"]
        if layer < 3:
            h = F.relu(h)
    return h


def bound_penalty(x: Tensor, spec: NCASpec) -> Tensor:
    """``bound_weight`` x mean squared overflow of the lattice beyond +-bound (0-dim)."""
    overflow = x - x.clamp(-spec.bound, spec.bound)
    return spec.bound_weight * overflow.square().mean()
