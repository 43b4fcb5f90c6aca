"""Mid-run checkpoints of a DDQN training (ours; docs/reliability.md, "Checkpoints").

A full-scale NCA seed takes over an hour on one core and a long-scale one several; a killed job
(Ctrl-C, a closed session, a lost machine) used to lose all of it. Every ``every_s`` seconds the
training loop writes everything it will read again to one file: both networks, the optimiser, the
lattice pools, the environment pool, the replay memory, the pending n-step backups, every random
generator, the curve, the best weights and the metrics logged so far. A rerun of the same job
(same run id) loads it and goes on from the step after it, and ends with the bytes an
uninterrupted run gives (tests/test_checkpoint.py). A file of another run id (the spec or the
code changed) is ignored and overwritten.

A CartPole pool saves its slots' states; a LunarLander pool, whose Box2D worlds cannot be copied,
saves each slot's reset seed and actions and replays them on load (checked against the saved
observations).
"""

from __future__ import annotations

import io
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch


def tensors_of(value: Any) -> Any:
    """``value`` with every numpy array inside (lists, tuples, dicts) as a tensor (for ``weights_only`` loads)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, dict):
        return {k: tensors_of(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(tensors_of(v) for v in value)
    return value


def capture(parts: dict[str, Any]) -> dict[str, Any]:
    """The state of every part: modules and optimisers by ``state_dict``, generators by their state,
    anything else by its own ``state_dict`` (pools, memories)."""
    states: dict[str, Any] = {}
    for name, part in parts.items():
        if isinstance(part, torch.Generator):
            states[name] = part.get_state()
        elif isinstance(part, np.random.Generator):
            states[name] = part.bit_generator.state
        else:
            states[name] = part.state_dict()
    return states


def restore(parts: dict[str, Any], states: dict[str, Any]) -> None:
    """Load what :func:`capture` took back into the same parts, in place."""
    for name, part in parts.items():
        state = states[name]
        if isinstance(part, torch.Generator):
            part.set_state(state)
        elif isinstance(part, np.random.Generator):
            part.bit_generator.state = state
        else:
            part.load_state_dict(state)


FORMAT = 2
"""The payload's layout; a file of another format (older ncactl) is ignored with a warning."""


class CheckpointMismatch(RuntimeError):
    """A checkpoint of this run id whose state cannot be restored (a replayed episode did not reach
    its saved observation): the job fails and its checkpoint is deleted, so the rerun starts over."""


class CheckpointFile(Protocol):
    """Where a checkpoint's bytes live (:class:`ncactl.store.CheckpointFile`: the store owns results/)."""

    def read(self) -> bytes | None: ...
    def write(self, data: bytes) -> None: ...
    def remove(self) -> None: ...


@dataclass
class Checkpoint:
    """One job's checkpoint.

    Args:
        file: where its bytes live (see :meth:`ncactl.store.Store.checkpoint_file`).
        key: the run id it belongs to; a file with another key is not loaded.
        every_s: seconds between saves (0: after every step; ``math.inf``: load, never save; the
            CLI's default is :data:`ncactl.options.CHECKPOINT_EVERY_S`).
        facts: strings saved with each checkpoint and listed in the resumed run's ``resumed_from``
            (the protocol's: the git commit that computed the steps before it).
    """

    file: CheckpointFile
    key: str
    every_s: float
    facts: dict[str, str] = field(default_factory=dict)
    _last: float = field(default_factory=time.monotonic, repr=False)

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.every_s

    def save(self, payload: dict[str, Any]) -> None:
        """Write ``payload`` (tensors, numbers, strings, containers) whole: a kill mid-write leaves the
        previous checkpoint. A write that fails (a full disk) warns and the training goes on: a
        checkpoint saves time, the run does not depend on it."""
        self._last = time.monotonic()
        buffer = io.BytesIO()
        torch.save({"key": self.key, "format": FORMAT, "payload": payload}, buffer)
        try:
            self.file.write(buffer.getvalue())
        except OSError as error:
            warnings.warn(f"checkpoint not saved ({error}); the training goes on", RuntimeWarning, stacklevel=2)

    def load(self) -> dict[str, Any] | None:
        """The saved payload of this run id, or None (no file, another run's, or unreadable: warned)."""
        data = self.file.read()
        if data is None:
            return None
        try:
            saved = torch.load(io.BytesIO(data), weights_only=True)
        except Exception as error:  # a torn or foreign file: the unpickler raises many kinds; start over
            warnings.warn(f"checkpoint unreadable ({type(error).__name__}: {error}); starting over",
                          RuntimeWarning, stacklevel=2)
            return None
        if not isinstance(saved, dict) or saved.get("key") != self.key:
            return None
        if saved.get("format") != FORMAT:
            warnings.warn(f"checkpoint of another format ({saved.get('format')}, this ncactl writes {FORMAT}); "
                          "starting over", RuntimeWarning, stacklevel=2)
            return None
        return saved["payload"]

    def discard(self) -> None:
        self.file.remove()
