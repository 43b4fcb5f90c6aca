"""The success test of a pre-training (docs/method.md section 3, success-gating).

Judged on the pre-trained weights alone, never changing them, for every method. Four measures,
each under a fixed protocol of the seed (the same lattices, inputs and fire masks for every NCA):

- ``xi``: the correlation length of the xi protocol (:func:`ncactl.pretrain.measure_xi`), which
  must be finite and lie in ``(xi_success, xi_max_fraction x min(H, W)]``: 0 is no correlation
  the fit can see, one beyond about L/2 a flat C(r).
- ``decay``: ``C(1) - C(min(H, W) // 2)`` of the same record (docs/method.md section 6), at least
  ``success_min_decay``. A lattice oscillating or frozen as a whole has a flat C(r): with the
  spatial mean removed it is all zeros (decay 0), without it all ones (decay 0). A C(r) that rises
  after r = 1 (the gamed fits of section 3) has a negative decay.
- ``variance``: the median over (lattice, site) of the temporal variance of the information
  channels in that record, above ``success_min_variance``: a dead or frozen lattice moves only
  at its clamped input cells, a few sites out of H x W, so its median is 0.
- ``reach``: the input reach R^2 at the output cells (:func:`ncactl.reach.input_reach`, median
  over the output features, 512 samples), above ``success_min_reach``: outputs blind to the
  observation fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ncactl import criticality
from ncactl.nca import NCA, Params, build_nca
from ncactl.pretrain import xi_of, xi_record
from ncactl.reach import input_reach
from ncactl.seeding import torch_generator
from ncactl.specs import PretrainSpec, RunSpec

MEASURES = ("xi", "decay", "variance", "reach")
REACH_SAMPLES = 512


@dataclass(frozen=True)
class SuccessTest:
    """Each measure's value and whether it passed its threshold."""
    values: dict[str, float]
    passed: dict[str, bool]

    @property
    def succeeded(self) -> bool:
        return all(self.passed.values())

    def failures(self) -> str:
        """``"decay 0.012, reach 0.019"``: the measures that failed, with their values."""
        return ", ".join(f"{name} {self.values[name]:.3g}" for name in MEASURES if not self.passed[name])


@torch.no_grad()
def record_measures(frames: torch.Tensor, spec: PretrainSpec, info_channels: int) -> dict[str, float]:
    """``xi``, ``decay`` and ``variance`` of a record.

    Args:
        frames: [T, B*info_channels, H, W], B lattices' information channels (``xi_record``).
    """
    _, profile = criticality.correlation_profile(frames, remove_spatial_mean=spec.remove_spatial_mean)
    t, _, h, w = frames.shape
    site_variance = frames.var(dim=0, unbiased=False).reshape(-1, info_channels, h, w).mean(dim=1)  # [B, H, W]
    return {"xi": xi_of(frames, spec), "decay": float(profile[1] - profile[-1]),
            "variance": float(site_variance.median())}


@torch.no_grad()
def measure(params: Params, nca: NCA, spec: PretrainSpec, seed: int) -> dict[str, float]:
    """The four measures of the module doc for one parameter set (tensors [1, ...])."""
    measures = record_measures(xi_record(params, nca, spec, seed), spec, nca.spec.channels - 1)
    reach = input_reach(params, nca, torch_generator(seed, "reach"), samples=REACH_SAMPLES)
    return {**measures, "reach": reach["r2_median"]}


def measure_state(spec: RunSpec, seed: int, state: dict[str, torch.Tensor]) -> dict[str, float]:
    """:func:`measure` of stored weights (a pre-training's ``state``) of the run spec's NCA."""
    nca = build_nca(spec, seed, state)
    return measure(nca.stacked(), nca, spec.pretrain, seed)


def judge(values: dict[str, float], spec: RunSpec) -> SuccessTest:
    """The success test of measured ``values`` against the spec's thresholds."""
    p = spec.pretrain
    xi, largest = values["xi"], p.xi_max_fraction * min(spec.nca.height, spec.nca.width)
    passed = {"xi": math.isfinite(xi) and p.xi_success < xi <= largest,
              "decay": values["decay"] >= p.success_min_decay,
              "variance": values["variance"] > p.success_min_variance,
              "reach": values["reach"] > p.success_min_reach}
    return SuccessTest(dict(values), passed)
