"""The lattice pool (docs/method.md section 2): fresh random lattices, and a pool that never takes back a NaN/Inf one."""

from __future__ import annotations

import torch
from torch import Tensor

from ncactl.seeding import uniform
from ncactl.specs import NCASpec


def random_lattices(n: int, spec: NCASpec, generator: torch.Generator) -> Tensor:
    """Fresh lattices, uniform in [-init_range, init_range]: [n, C, H, W]."""
    shape = (n, spec.channels, spec.height, spec.width)
    return (uniform(shape, generator) * 2 - 1) * spec.init_range


class LatticePool:
    """A pool of lattices (docs/method.md section 2) that never takes back a NaN/Inf lattice.

    ``sample`` draws a batch and swaps ``fresh`` of it for fresh random lattices; ``put_back``
    writes the evolved lattices back, replacing every non-finite one by a fresh lattice and
    counting it in ``nonfinite_replaced``. The lattices live on ``device``; every random draw is
    made on the CPU (the generator's), so a pool holds the same lattices on every device.
    """

    def __init__(self, size: int, spec: NCASpec, generator: torch.Generator, device: str | torch.device = "cpu"):
        self.spec = spec
        self.generator = generator
        self.device = torch.device(device)
        self.lattices = random_lattices(size, spec, generator).to(self.device)
        self.nonfinite_replaced = 0

    def __len__(self) -> int:
        return self.lattices.shape[0]

    def sample(self, batch: int, fresh: int) -> tuple[Tensor, Tensor]:
        """Return (indices long [batch], lattices [batch, C, H, W]), ``fresh`` of them new."""
        if batch > len(self):
            raise ValueError(f"cannot sample {batch} lattices from a pool of {len(self)}")
        index = torch.randperm(len(self), generator=self.generator)[:batch].to(self.device)
        lattices = self.lattices[index].clone()
        if fresh:
            lattices[:fresh] = random_lattices(fresh, self.spec, self.generator).to(self.device)
        return index, lattices

    def state_dict(self) -> dict:
        """The lattices (on the CPU) and the replacement count; the generator is its owner's to save."""
        return {"lattices": self.lattices.cpu().clone(), "nonfinite_replaced": self.nonfinite_replaced}

    def load_state_dict(self, state: dict) -> None:
        self.lattices.copy_(state["lattices"])
        self.nonfinite_replaced = int(state["nonfinite_replaced"])

    def put_back(self, index: Tensor, lattices: Tensor) -> int:
        """Write lattices [batch, C, H, W] back; return how many non-finite ones were replaced."""
        lattices = lattices.detach().to(self.device, copy=True)
        bad = ~torch.isfinite(lattices).flatten(1).all(dim=1)
        n_bad = int(bad.sum())
        if n_bad:
            lattices[bad] = random_lattices(n_bad, self.spec, self.generator).to(self.device)
            self.nonfinite_replaced += n_bad
        self.lattices[index.to(self.device)] = lattices
        return n_bad
