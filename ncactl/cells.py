"""Per-cell kernels on cells-last lattice memory: matmuls with the convolutions' numbers.

:mod:`ncactl.nca` stores a batch of lattices ``[B, P, C, H, W]`` cells-last, memory
``[B, H, W, P, C]``, so every cell's channels of every population member are one row of a
``[B*H*W, P, C]`` matrix. On that memory a 1x1 conv is a matmul on the rows, and a 3x3 conv is a
matmul on the rows of its im2col. On this CPU build the matmul computes each output as the 1x1 or
channels_last 3x3 conv does (the same products summed in the same order), so these kernels give
the convs' numbers bit for bit, which ``tests/test_nca.py`` checks; they are faster because they
skip the conv's dispatch and layout work, and they treat every row on its own, so a lattice's
numbers never depend on the batch or population around it.

Autograd: only :func:`cell_linear` has a backward (:class:`_CellLinear`); the im2col perception
and the population kernels are for passes without gradients.
"""

from __future__ import annotations

import torch
from torch import Tensor


def needs_grad(*tensors: Tensor) -> bool:
    """Whether autograd will record an op on ``tensors``."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def add_relu_(out: Tensor, bias: Tensor) -> Tensor:
    """``out = relu(out + bias)`` in place, in one pass on the CPU (``aten._add_relu_``, which CUDA lacks)."""
    if out.device.type == "cpu":
        return torch.ops.aten._add_relu_(out, bias)
    return out.add_(bias).relu_()


def linear(rows: Tensor, weight: Tensor, bias: Tensor, relu: bool) -> Tensor:
    """rows [M, I] @ weight.T [I, O] + bias [O], then ReLU if ``relu``: [M, O].

    With the ReLU the bias is added in the same pass (``_add_relu_``) instead of being copied
    into the output before the matmul (``addmm``): one pass over [M, O] instead of three, and the
    same numbers (the matmul's sum plus the bias, rounded once).
    """
    if relu:
        return add_relu_(torch.mm(rows, weight.t()), bias)
    return torch.addmm(bias, rows, weight.t())


class _CellLinear(torch.autograd.Function):
    """:func:`linear` on the rows [M, I] of channels_last cells, with the 1x1 conv's weight and
    bias gradients (``aten.convolution_backward``).

    The matmul's forward and input gradient are the 1x1 conv's bit for bit; its weight gradient
    would sum the M cells in another order than oneDNN's conv backward, so that one stays the
    conv's, which keeps every gradient (and the committed pre-training cache) what it was.
    """

    @staticmethod
    def forward(ctx, rows: Tensor, weight: Tensor, bias: Tensor, shape: tuple[int, int, int], relu: bool) -> Tensor:
        out = linear(rows, weight, bias, relu)
        ctx.save_for_backward(rows, weight, out if relu else None)
        ctx.shape = shape
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        rows, weight, out = ctx.saved_tensors
        b, h, w = ctx.shape
        o, i = weight.shape
        grad = grad.contiguous() if out is None else torch.ops.aten.threshold_backward(grad, out, 0)
        needs_rows, needs_weight, needs_bias = ctx.needs_input_grad[:3]
        grad_weight = grad_bias = None
        if needs_weight or needs_bias:
            def conv_view(t: Tensor, channels: int) -> Tensor:  # [M, K] rows -> [B, K, H, W] channels_last
                return t.view(b, h, w, channels).permute(0, 3, 1, 2)

            _, grad_weight, grad_bias = torch.ops.aten.convolution_backward(
                conv_view(grad, o), conv_view(rows, i), weight.view(o, i, 1, 1), [o], [1, 1], [0, 0], [1, 1],
                False, [0, 0], 1, [False, needs_weight, needs_bias])
            grad_weight = None if grad_weight is None else grad_weight.view(o, i)
        return grad @ weight if needs_rows else None, grad_weight, grad_bias, None, None


def cell_linear(rows: Tensor, weight: Tensor, bias: Tensor, shape: tuple[int, int, int], relu: bool) -> Tensor:
    """A per-cell layer: rows [M, I] of the M = B*H*W cells of ``shape`` (B, H, W) -> [M, O].

    Args:
        weight: [O, I]; bias: [O].
    """
    if needs_grad(rows, weight, bias):
        return _CellLinear.apply(rows, weight, bias, shape, relu)
    return linear(rows, weight, bias, relu)


BMM_NAIVE_BELOW = 400
"""torch's CPU ``bmm`` multiplies matrices with fewer multiply-adds per matrix than this by a plain
loop instead of the BLAS kernel ``mm`` uses, summing in another order; ``PerMember`` steps round it."""


class PerMember:
    """A per-cell layer of P population members, its weights laid out once (no autograd).

    ``layer(rows [M, P, I], relu) -> [M, P, O]``. Up to two members (DDQN's policy and target)
    one matmul each on the member's strided rows; more (an ES population) one batched matmul; a
    single output an explicit reduction (matrix-vector kernels sum in an order that depends on
    P). Either way each row's numbers are its own, whatever the rows and members beside it.

    Args:
        weight: [P, O, I]; bias: [P, O].
    """

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        self.members, self.outputs = weight.shape[:2]
        if self.outputs == 1:
            self.weight, self.bias = weight[:, 0], bias
        elif self.members <= 2:
            self.weight = [weight[k].t() for k in range(self.members)]
            self.bias = [bias[k] for k in range(self.members)]
        else:
            self.weight, self.bias = weight.transpose(1, 2), bias.unsqueeze(1)

    def __call__(self, rows: Tensor, relu: bool) -> Tensor:
        if self.outputs == 1:
            out = (rows * self.weight).sum(dim=-1, keepdim=True) + self.bias
            return out.relu_() if relu else out
        if self.members > 2 and rows.shape[0] * rows.shape[2] * self.outputs < BMM_NAIVE_BELOW:
            return torch.stack([PerMember(w.t().unsqueeze(0), b.unsqueeze(0))(rows[:, k:k + 1], relu)[:, 0]
                                for k, (w, b) in enumerate(zip(self.weight, self.bias[:, 0], strict=True))], dim=1)
        if self.members == 1:
            w, b = self.weight[0], self.bias[0]
            return (add_relu_(torch.mm(rows[:, 0], w), b) if relu else torch.addmm(b, rows[:, 0], w)).unsqueeze(1)
        if self.members == 2:  # each member's matmul writes its strided slice of one [M, 2, O] (no stack copy)
            out = rows.new_empty(rows.shape[0], 2, self.outputs)
            for k, (w, b) in enumerate(zip(self.weight, self.bias, strict=True)):
                if relu:
                    add_relu_(torch.mm(rows[:, k], w, out=out[:, k]), b)
                else:
                    torch.addmm(b, rows[:, k], w, out=out[:, k])
            return out
        out = torch.bmm(rows.transpose(0, 1), self.weight)  # [P, M, O]
        out = add_relu_(out, self.bias) if relu else out.add_(self.bias)
        return out.transpose(0, 1)


class Im2colPerception:
    """ReLU of the 3x3 perception (zero padding) as a matmul on the im2col rows (no autograd).

    The channels_last conv's numbers (the same products in the same order, (kh, kw, c)) at a
    fraction of its cost for small batches, where oneDNN's kernels run at a few GFLOP/s.
    ``perceive(cells [B, H, W, P, C] contiguous) -> [B*H*W, P, F]``.

    Args:
        weight: [P, F, C, 3, 3]; bias: [P, F].
    """

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        p, f, c = weight.shape[:3]
        self.kernel = weight.permute(0, 3, 4, 2, 1).reshape(p, 9 * c, f)  # rows ordered (kh, kw, c)
        self.bias = bias.unsqueeze(1)
        self._padded: Tensor | None = None  # [P, B, H+2, W+2, C], its border zero for good

    def __call__(self, cells: Tensor) -> Tensor:
        b, h, w, p, c = cells.shape
        if self._padded is None or self._padded.shape != (p, b, h + 2, w + 2, c):
            self._padded = cells.new_zeros(p, b, h + 2, w + 2, c)
        padded = self._padded
        # member-major, so that a window row (3 cells x C channels) is contiguous: the im2col copy
        # below then moves runs of 3C numbers instead of C (2-3x faster for a population)
        padded[:, :, 1:-1, 1:-1].copy_(cells.permute(3, 0, 1, 2, 4))
        sp, sb, sh, sw, _ = padded.stride()
        windows = padded.as_strided((p, b, h, w, 3, 3 * c), (sp, sb, sh, sw, sh, 1))
        columns = windows.reshape(p, b * h * w, 9 * c)  # the one copy: [P, B*H*W, 9C]
        out = torch.bmm(columns, self.kernel) if p > 1 else torch.mm(columns[0], self.kernel[0]).unsqueeze(0)
        return add_relu_(out, self.bias).transpose(0, 1)
