"""Which files a report render wrote: :func:`wrote` is told of each one while :func:`tracking` is active,
so the render can remove, afterwards, the files an earlier render left that it did not write."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

_WRITTEN: ContextVar[set[Path] | None] = ContextVar("written", default=None)


def wrote(path: Path) -> Path:
    """Note ``path`` as written by the render being tracked (a no-op outside :func:`tracking`)."""
    written = _WRITTEN.get()
    if written is not None:
        written.add(Path(path).resolve())
    return path


@contextmanager
def tracking() -> Iterator[set[Path]]:
    """The set of (resolved) paths written inside the ``with`` block."""
    written: set[Path] = set()
    token = _WRITTEN.set(written)
    try:
        yield written
    finally:
        _WRITTEN.reset(token)
