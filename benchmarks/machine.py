"""One line naming the machine a benchmark ran on (CPU model and the vector units bf16 and
fp32 matmuls run on, cores, memory, torch): the 2-core machines of this project differ from
session to session, and bf16 timings depend on AMX / AVX512-BF16."""

from __future__ import annotations

import os
import platform

import torch

BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def _cpuinfo_field(name: str) -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith(name))
    except (OSError, StopIteration):
        return None


def cpu_vector_units(flags: set[str]) -> str:
    """E.g. ``"AVX512, bf16 via amx_bf16"`` or ``"AVX512, no AMX or AVX512-BF16"``."""
    capability = torch.backends.cpu.get_cpu_capability()
    bf16 = [flag for flag in BF16_FLAGS if flag in flags]
    return f"{capability}, " + (f"bf16 via {', '.join(bf16)}" if bf16 else "no AMX or AVX512-BF16")


def machine_description() -> str:
    cpu = _cpuinfo_field("model name") or platform.processor() or platform.machine()
    flags = set((_cpuinfo_field("flags") or "").split())
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem_gib = float("nan")
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{os.cpu_count()} CPU cores ({cpu}; {cpu_vector_units(flags)}), {mem_gib:.0f} GiB, "
        f"{gpu}, torch {torch.__version__}"
    )
