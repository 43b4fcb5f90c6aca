"""Shared machinery of the benchmarks: interleaved timing, load monitoring, results, the table.

Every benchmark times its subject and its reference in the same process: repetitions are
interleaved (subject, reference, subject, ...; the order rotates each round) so a change of
background load hits both, and the per-call median over the repetitions is reported.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ncactl.store import atomic_write


@dataclass(frozen=True)
class Timing:
    """Seconds per call: median over repetitions, the fastest / slowest one, the wall median."""

    median: float
    low: float
    high: float
    calls: int
    wall: float

    @property
    def spread(self) -> float:
        """(slowest - fastest) / median: how noisy the repetitions were."""
        return (self.high - self.low) / self.median if self.median else 0.0


CPU = time.thread_time
"""This thread's CPU time: with one torch thread, the cost of the code itself. The wall clock
also counts the time the scheduler gave to other processes (this 2-core machine is shared), so
single-thread benchmarks time CPU and keep the wall median beside it."""
WALL = time.perf_counter


def interleaved(cases: dict[str, Callable[[], Any]], *, reps: int = 5, chunk_s: float = 0.05,
                warmup: int = 2, max_calls: int = 10_000, clock: Callable[[], float] = CPU) -> dict[str, Timing]:
    """Time every case in interleaved rounds; return per-call timings on ``clock``.

    Each case is calibrated to ``chunk_s`` seconds per repetition (at least one call), then
    ``reps`` rounds run every case once each, rotating the order from round to round. With
    ``chunk_s <= 0`` every repetition is one call and there is no calibration call.
    """
    calls = {}
    for name, fn in cases.items():
        for _ in range(warmup):
            fn()
        if chunk_s <= 0:
            calls[name] = 1
            continue
        started = clock()
        fn()
        one = max(clock() - started, 1e-7)
        calls[name] = max(1, min(max_calls, round(chunk_s / one)))
    samples: dict[str, list[float]] = {name: [] for name in cases}
    walls: dict[str, list[float]] = {name: [] for name in cases}
    names = list(cases)
    for r in range(reps):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            fn, n = cases[name], calls[name]
            wall0, started = time.perf_counter(), clock()
            for _ in range(n):
                fn()
            samples[name].append((clock() - started) / n)
            walls[name].append((time.perf_counter() - wall0) / n)
    return {name: Timing(statistics.median(s), min(s), max(s), calls[name], statistics.median(walls[name]))
            for name, s in samples.items()}


def timed_once(fn: Callable[[], Any]) -> tuple[float, Any]:
    """(wall seconds, return value) of one call."""
    started = time.perf_counter()
    value = fn()
    return time.perf_counter() - started, value


# ----------------------------------------------------------------------------- load monitoring

def _busy_jiffies() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs from /proc/stat (0, 0 where it is unreadable)."""
    try:
        fields = [float(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    return sum(fields[:8]) - idle, sum(fields[:8])


class LoadMonitor:
    """How many cores other processes kept busy while a block ran.

    ``with LoadMonitor() as load: ...`` then ``load.other_cores``: the machine's busy CPU time
    minus this process's own (and its waited-for children's) CPU time, divided by wall time.
    """

    def __enter__(self) -> LoadMonitor:
        self._busy0, self._total0 = _busy_jiffies()
        self._own0 = _own_cpu()
        self._wall0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        busy1, total1 = _busy_jiffies()
        wall = time.perf_counter() - self._wall0
        self.wall_s = wall
        if total1 <= self._total0 or wall <= 0:
            self.other_cores = float("nan")
            return
        cores = os.cpu_count() or 1
        busy_s = (busy1 - self._busy0) / (total1 - self._total0) * cores * wall
        self.own_cores = (_own_cpu() - self._own0) / wall
        self.other_cores = max(0.0, busy_s / wall - self.own_cores)


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


# ----------------------------------------------------------------------------- results

@dataclass
class Result:
    """One row of the table and one entry of latest.json.

    ``goal`` is compared with ``ratio`` (or with ``value`` where there is no reference) by
    ``op`` (">=" or "<="); a goal of None is an informational row.
    """

    name: str
    value: float
    unit: str
    reference: float | None = None
    ratio: float | None = None
    goal: float | None = None
    op: str = ">="
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.ratio is None and self.reference not in (None, 0):
            self.ratio = self.value / self.reference

    @property
    def met(self) -> bool | None:
        if self.goal is None:
            return None
        checked = self.ratio if self.ratio is not None else self.value
        if checked is None or checked != checked:
            return False
        return checked >= self.goal if self.op == ">=" else checked <= self.goal

    def as_json(self) -> dict[str, Any]:
        return {"value": self.value, "reference": self.reference, "ratio": self.ratio, "goal": self.goal,
                "goal_op": self.op, "goal_on": "ratio" if self.ratio is not None else "value",
                "met": self.met, "unit": self.unit, "note": self.note, **self.extra}


def fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if v != v:
        return "nan"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1e5 or a < 1e-3:
        return f"{v:.3g}"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    return f"{v:.3g}"


def table(rows: list[Result], title: str) -> str:
    """A fixed-width text table: name, value, unit, reference, ratio, goal, met."""
    header = ("name", "value", "unit", "reference", "ratio", "goal", "met")
    body = []
    for r in rows:
        goal = "-" if r.goal is None else f"{r.op} {fmt(r.goal)}"
        met = "-" if r.met is None else ("yes" if r.met else "NO")
        body.append((r.name, fmt(r.value), r.unit, fmt(r.reference), fmt(r.ratio), goal, met))
    widths = [max(len(str(line[i])) for line in [header, *body]) for i in range(len(header))]
    lines = [title, "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    for line in body:
        lines.append("  ".join(str(c).ljust(w) if i in (0, 2) else str(c).rjust(w)
                               for i, (c, w) in enumerate(zip(line, widths, strict=True))))
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    """CPU model, cores, torch version and threads, date: the ``_machine`` block of latest.json."""
    from ncactl import machine

    return {
        "cpu": machine.cpu_model(), "cores": os.cpu_count(), "isa": machine.isa_flags(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "python": platform.python_version(), "platform": platform.platform(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(), "kernels": machine.kernel_settings(),
    }


def write_json(results: list[Result], machine: dict[str, Any], path: Path,
               details: dict[str, Any] | None = None) -> None:
    """Write ``{name: {...}, "_machine": {...}, "_details": {...}}`` atomically."""
    data: dict[str, Any] = {r.name: r.as_json() for r in results}
    data["_machine"] = machine
    if details:
        data["_details"] = details
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2, default=float) + "\n"))
