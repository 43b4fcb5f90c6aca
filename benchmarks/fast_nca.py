"""Candidate fast paths for ncactl's NCA step (measured by the benchmarks, not used by ncactl).

- Cells-last lattices (logical [B, P, C, H, W], memory [B, H, W, P, C]) for batches of 32+: this
  candidate was adopted, ``ncactl.nca.run_steps`` does it since it was measured here, so the
  "fast_nca" rows for the learned perception now time ncactl against itself (a control, ~1x).
- :func:`update_delta_fast`, a drop-in for ``update_delta`` that folds, for
  ``perception="sobel"``, the fixed identity/Sobel/Laplacian depthwise filters and the first 1x1
  layer into one full 3x3 conv (a linear map followed by a linear map is one linear map; the
  padding / circular pad is applied to the lattice first, so the fold is exact for both
  boundaries). For the learned perception it is ncactl's own ``update_delta`` on cells-last
  lattices.

``patched(fold_sobel=True)`` swaps ``update_delta_fast`` into ``ncactl.nca`` for the duration of
a ``with`` block (ncactl looks it up by name at call time), so the benchmarks can measure whole
rollouts and DDQN steps with it.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor

from ncactl import nca
from ncactl.specs import NCASpec

_BANK4 = nca._sobel_bank(1)[:, 0].contiguous()  # [4, 3, 3]: identity, Sobel x, Sobel y, Laplacian


def cells_last(x: Tensor) -> Tensor:
    """The same lattices [B, P, C, H, W] stored as [B, H, W, P, C] (channels innermost)."""
    return x.permute(0, 3, 4, 1, 2).contiguous().permute(0, 3, 4, 1, 2)


def update_delta_fast(params: dict[str, Tensor], x: Tensor, spec: NCASpec) -> Tensor:
    """f(perceive(x)) for every lattice and population member (as ``ncactl.nca.update_delta``).

    Args:
        x: [B, P, C, H, W].
    Returns:
        dx: [B, P, C_w, H, W] (channels-last strides underneath).
    """
    if spec.perception == "learned":
        return nca.update_delta(params, cells_last(x), spec)
    b, p, c, h, w = x.shape
    flat = x.reshape(b, p * c, h, w).contiguous(memory_format=torch.channels_last)
    if spec.boundary == "circular":
        flat, padding = F.pad(flat, (1, 1, 1, 1), mode="circular"), 0
    else:
        padding = 1
    hidden_w = params["hidden_w"]  # [P, O, 4C]; column 4c + k is filter k on channel c
    o = hidden_w.shape[1]
    folded = torch.einsum("pock,kij->pocij", hidden_w.view(p, o, c, 4), _BANK4.to(x.dtype))
    hidden = F.relu(F.conv2d(flat, folded.reshape(p * o, c, 3, 3), params["hidden_b"].reshape(-1),
                             padding=padding, groups=p))
    delta = nca._pointwise(hidden, params["update_w"], params["update_b"])
    return delta.reshape(b, p, -1, h, w)


@contextlib.contextmanager
def patched(fold_sobel: bool = False):
    """Use ``update_delta_fast`` inside ``ncactl.nca`` when ``fold_sobel``; otherwise ncactl as is.

    (The cells-last proposal this used to patch in is now part of ``ncactl.nca.run_steps``.)
    """
    original = nca.update_delta
    if fold_sobel:
        nca.update_delta = update_delta_fast
    try:
        yield
    finally:
        nca.update_delta = original
