"""Candidate fast paths for ncactl's NCA step (measured by the benchmarks, not used by ncactl).

Both give ncactl's results up to float reassociation:

- :func:`run_steps_fast` (the proposal for ncactl: one line at the top of ``run_steps``): for
  batches of 32+ lattices the lattice is stored "cells-last" (:func:`cells_last`: logical shape
  [B, P, C, H, W], memory [B, H, W, P, C]). ``x.reshape(B, P*C, H, W)`` inside ncactl's
  ``update_delta`` is then a ``torch.channels_last`` *view* (no copy per step), oneDNN runs the
  3x3 and 1x1 convs in its NHWC kernels, and the clamp / fire-mask / residual arithmetic keeps
  the layout (elementwise ops follow their first operand's layout);
- :func:`update_delta_fast`, a drop-in for ``update_delta`` that also folds, for
  ``perception="sobel"``, the fixed identity/Sobel/Laplacian depthwise filters and the first 1x1
  layer into one full 3x3 conv (a linear map followed by a linear map is one linear map; the
  padding / circular pad is applied to the lattice first, so the fold is exact for both
  boundaries).

``patched()`` swaps ``run_steps_fast`` (and optionally ``update_delta_fast``) into ``ncactl.nca``
for the duration of a ``with`` block (ncactl looks both up by name at call time), so the
benchmarks can measure whole rollouts and DDQN steps with them.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor

from ncactl import nca
from ncactl.specs import NCASpec

_BANK4 = nca._sobel_bank(1)[:, 0].contiguous()  # [4, 3, 3]: identity, Sobel x, Sobel y, Laplacian


_NCACTL_RUN_STEPS = nca.run_steps


def cells_last(x: Tensor) -> Tensor:
    """The same lattices [B, P, C, H, W] stored as [B, H, W, P, C] (channels innermost)."""
    return x.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)


CELLS_LAST_MIN_BATCH = 32
"""Below this many lattices per parameter set the step is per-op overhead bound and the
permuted layout measured slower (batch 1: ~0.9x), so small batches keep ncactl's layout."""


def run_steps_fast(params: dict[str, Tensor], x: Tensor, *args, **kwargs) -> Tensor:
    """ncactl's run_steps on a cells-last copy of x when the batch is large enough.

    Same arguments, same result up to float rounding. In ncactl this is, at the top of
    ``run_steps``: ``if x.shape[0] >= 32: x = x.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)``.
    """
    if x.shape[0] >= CELLS_LAST_MIN_BATCH:
        x = cells_last(x)
    return _NCACTL_RUN_STEPS(params, x, *args, **kwargs)


def _pointwise_cl(y: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """ncactl's grouped 1x1 layer; y: [B, P*I, H, W] (channels-last), weight [P, O, I], bias [P, O]."""
    p, o, i = weight.shape
    return F.conv2d(y, weight.reshape(p * o, i, 1, 1), bias.reshape(p * o), groups=p)


def update_delta_fast(params: dict[str, Tensor], x: Tensor, spec: NCASpec) -> Tensor:
    """f(perceive(x)) for every lattice and population member (as ``ncactl.nca.update_delta``).

    Args:
        x: [B, P, C, H, W].
    Returns:
        dx: [B, P, C_w, H, W] (channels-last strides underneath).
    """
    b, p, c, h, w = x.shape
    flat = x.reshape(b, p * c, h, w).contiguous(memory_format=torch.channels_last)
    if spec.boundary == "circular":
        flat, padding = F.pad(flat, (1, 1, 1, 1), mode="circular"), 0
    else:
        padding = 1
    if spec.perception == "learned":
        kernel = params["perceive_w"]
        perceived = F.relu(F.conv2d(flat, kernel.reshape(p * kernel.shape[1], c, 3, 3),
                                    params["perceive_b"].reshape(-1), padding=padding, groups=p))
        hidden = F.relu(_pointwise_cl(perceived, params["hidden_w"], params["hidden_b"]))
    else:
        hidden_w = params["hidden_w"]  # [P, O, 4C]; column 4c + k is filter k on channel c
        o = hidden_w.shape[1]
        folded = torch.einsum("pock,kij->pocij", hidden_w.view(p, o, c, 4), _BANK4.to(x.dtype))
        hidden = F.relu(F.conv2d(flat, folded.reshape(p * o, c, 3, 3), params["hidden_b"].reshape(-1),
                                 padding=padding, groups=p))
    delta = _pointwise_cl(hidden, params["update_w"], params["update_b"])
    return delta.reshape(b, p, -1, h, w)


@contextlib.contextmanager
def patched(fold_sobel: bool = False):
    """Use ``run_steps_fast`` (and, with ``fold_sobel``, ``update_delta_fast``) inside ``ncactl.nca``.

    Without ``fold_sobel`` ncactl's own update_delta runs on the cells-last lattices: exactly the
    one-line change proposed for ncactl.
    """
    originals = nca.run_steps, nca.update_delta
    nca.run_steps = run_steps_fast
    if fold_sobel:
        nca.update_delta = update_delta_fast
    try:
        yield
    finally:
        nca.run_steps, nca.update_delta = originals
