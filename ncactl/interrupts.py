"""SIGINT / SIGTERM during a protocol: stop at once and store nothing false (README, faults).

While :func:`interruptible` is active in the main thread, the first SIGINT or SIGTERM raises
:class:`Interrupted` where the main thread is; later ones are ignored until the protocol has
cleaned up (so a second Ctrl-C cannot cut the cleanup short). ``Interrupted`` derives from
``BaseException``, so the ``except Exception`` that stores a job's failure never catches it;
and a job that fails after the signal (a library that turned the interrupt into another error,
as ``torch._dynamo``'s half-imported module once did) asks :func:`received` and re-raises
instead of storing a bogus failure.

Pool workers ignore SIGINT (a terminal's Ctrl-C reaches the whole process group; the parent
decides) and die on SIGTERM, which is how the parent abandons the jobs in flight.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_STATUS = 130  # 128 + SIGINT, the shell's status for a Ctrl-C (also used for SIGTERM)

_state = {"signal": None}


class Interrupted(BaseException):
    """A protocol was stopped by a signal. ``done``: its jobs whose results are stored now;
    ``not_started``: the others (queued, or in flight and abandoned), which a rerun runs."""

    def __init__(self, signum: int, done: int = 0, not_started: int = 0):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.done, self.not_started = signum, done, not_started


def received() -> int | None:
    """The signal that arrived inside :func:`interruptible` in this process, or None."""
    return _state["signal"]


def _handler(signum: int, frame) -> None:
    if _state["signal"] is None:
        _state["signal"] = signum
        raise Interrupted(signum)


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Turn SIGINT / SIGTERM into :class:`Interrupted` (once) while active; restore the old handlers
    after. Outside the main thread (where Python cannot set handlers) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["signal"] = None
    previous = {s: signal.signal(s, _handler) for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        _state["signal"] = None


def worker_init() -> None:
    """Pool worker initializer: ignore SIGINT, die on SIGTERM (the parent's way to abandon a job)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
