"""What a protocol command (``pretrain``, ``train``, ``ablate``) is asked for: one frozen object.

The CLI parses its options into :class:`ProtocolOptions` and hands it to
:func:`ncactl.protocol.run_protocol`; a notebook builds one itself. Kept apart from
:mod:`ncactl.protocol` (and free of torch) so that ``ncactl --help`` does not import torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from ncactl.store import FULL_SCALE

CHECKPOINT_EVERY_S = 300.0
"""Seconds between a DDQN job's checkpoints by default (a few tenths of a second each at full scale)."""


class Backend(StrEnum):
    """Where jobs run: this process or a local process pool (``local``), or Ray tasks."""
    local = "local"
    ray = "ray"


class Device(StrEnum):
    """Where training runs (not part of a run's identity)."""
    cpu = "cpu"
    cuda = "cuda"


class Weights(StrEnum):
    """Which stored weights of a run: the end of training, or the best validation point."""
    final = "final"
    best = "best"


class OptionsError(ValueError):
    """Options that contradict each other (one message, said in the CLI's words)."""


@dataclass(frozen=True)
class ProtocolOptions:
    """The options of a protocol command; every field has the CLI's default.

    ``quiet``, ``mirror`` and ``mlflow_uri`` are for the caller (the CLI's progress display, and the
    MLflow mirror it brings level after the jobs, :func:`ncactl.store.mirror_to_mlflow`);
    :func:`~ncactl.protocol.run_protocol` reads the others.
    """

    results: Path = Path("results")
    """The results directory (the store)."""
    scale: str = FULL_SCALE
    """Named scale from experiments.yaml (smoke, full, long, ...)."""
    seeds: int | None = None
    """Run seeds 0..N-1 (None: each variant's own count)."""
    seed: int | None = None
    """Run this one seed (exclusive with ``seeds``)."""
    variants: tuple[str, ...] | None = None
    """Run only these variants (None: every variant of the experiment)."""
    workers: int = 1
    """Parallel jobs, one torch thread each."""
    backend: Backend = Backend.local
    ray_address: str | None = None
    """Join this Ray cluster (None: a local one)."""
    device: Device = Device.cpu
    checkpoint_every: float = CHECKPOINT_EVERY_S
    """Seconds between a DDQN job's checkpoints (0: none saved; :mod:`ncactl.checkpoint`)."""
    force: bool = False
    """Rerun jobs that are already done."""
    dry_run: bool = False
    """List what each job would do and an estimate of its cost; run nothing (the CLI's ``--dry-run``)."""
    skip_failed: bool = False
    """Count jobs stored as failed as done (default: retry them)."""
    quiet: bool = False
    mirror: bool = True
    mlflow_uri: str | None = None

    def __post_init__(self) -> None:
        if self.seeds is not None and self.seed is not None:
            raise OptionsError("give --seeds or --seed, not both")
        object.__setattr__(self, "results", Path(self.results))
        object.__setattr__(self, "backend", Backend(self.backend))
        object.__setattr__(self, "device", Device(self.device))
        if self.variants is not None:
            object.__setattr__(self, "variants", tuple(self.variants))
