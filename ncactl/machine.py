"""Which machine a run's numbers came from (recorded in every manifest; README, reproducibility).

The same spec and seed give the same bytes on the same kind of CPU. Across CPUs the kernels that
torch picks differ with the instruction set (ATen's vectorised kernels, MKL's BLAS code path,
oneDNN's JIT convolutions), and so do the last bits of a float, which a training loop amplifies
(``benchmarks/cross_cpu.py``). So the manifest records the CPU model, its instruction-set flags,
torch's CPU capability, the thread count and any kernel-forcing variable that was set.

:data:`PORTABLE_KERNELS` is the portable mode (``make ... PORTABLE=1``): MKL and oneDNN pinned
to their AVX2 code paths, which gave the same bytes here whether ATen ran its AVX2 or its AVX-512
kernels, i.e. what any AVX2 machine runs natively.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

import torch

KERNEL_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA", "OMP_NUM_THREADS")
"""Environment variables that change which CPU kernels run (read when torch loads)."""

PORTABLE_KERNELS = {"MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
"""The portable mode's settings (the Makefile's PORTABLE=1 exports the same)."""

ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's ``key: value`` lines of /proc/cpuinfo (empty where there is none)."""
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                break
            key, _, value = line.partition(":")
            info[key.strip()] = value.strip()
    except OSError:
        pass
    return info


def cpu_model() -> str:
    """The CPU's model name, e.g. ``Intel(R) Xeon(R) Processor @ 2.00GHz``."""
    return _cpuinfo().get("model name") or platform.processor() or "unknown"


def cpu_vendor() -> str:
    """The CPU's vendor id, e.g. ``GenuineIntel`` or ``AuthenticAMD`` (``unknown`` where none is reported)."""
    return _cpuinfo().get("vendor_id") or "unknown"


def isa_flags() -> list[str]:
    """The vector instruction sets among :data:`ISA_FLAGS` that the CPU reports."""
    flags = set(_cpuinfo().get("flags", "").split())
    return [flag for flag in ISA_FLAGS if flag in flags]


def kernel_settings() -> dict[str, str]:
    """The kernel-forcing variables set in this process's environment."""
    return {name: os.environ[name] for name in KERNEL_VARIABLES if name in os.environ}


def portable() -> bool:
    """Whether this process runs the portable mode's kernels."""
    return all(os.environ.get(name) == value for name, value in PORTABLE_KERNELS.items())


def machine_info() -> dict:
    """The manifest's ``machine`` block: CPU, its instruction sets, torch's capability and threads."""
    return {"cpu": cpu_model(), "isa": isa_flags(), "arch": platform.machine(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
            "kernels": kernel_settings(), "portable": portable()}
