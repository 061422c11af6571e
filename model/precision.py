"""Which arithmetic the model runs in on this machine: bf16 where the CPU multiplies bf16 natively, else fp32.

On Xeons with AMX (``amx_bf16``) or AVX512-BF16 (``avx512_bf16``), oneDNN runs bf16 convolutions about twice as
fast as fp32 (issue 13: train step 1.9-2.4x, inference 2.4x measured on such a CPU); AMD EPYCs with AVX-512
have AVX512-BF16 too. Elsewhere (AVX2 only, as the project's first EPYC) bf16 is emulated and slower than fp32, so
``auto`` keeps fp32 there. CUDA keeps its fp16 AMP. Master weights, the loss and PnP stay fp32 in every case.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

from xray6d.errors import ConfigError
from xray6d.model.config import PRECISIONS


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux ``/proc/cpuinfo``; empty where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def native_bf16() -> bool:
    """Does this CPU multiply bf16 in hardware (AMX or AVX512-BF16)?"""
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def cpu_isa() -> str:
    """A short name of what the CPU offers the model: ``amx``, ``avx512_bf16``, ``avx512``, ``avx2`` or ``basic``."""
    f = cpu_flags()
    for name, flag in (("amx", "amx_bf16"), ("avx512_bf16", "avx512_bf16"), ("avx512", "avx512f"), ("avx2", "avx2")):
        if flag in f:
            return name
    return "basic"


def resolve(precision: str, device: torch.device) -> str:
    """``fp32`` or ``bf16`` for a CPU run (``amp`` for CUDA, which uses fp16 autocast); ``auto`` picks bf16 only
    where it is native. Raises :class:`ConfigError` for anything else, or bf16 asked on CUDA."""
    if precision not in PRECISIONS:
        raise ConfigError(None, "--precision", f"is {precision[:20]!r}; allowed: {', '.join(PRECISIONS)}")
    if device.type == "cuda":
        if precision == "bf16":
            raise ConfigError(None, "--precision", "bf16 is the CPU path; on CUDA training uses fp16 AMP")
        return "amp"
    if precision == "auto":
        return "bf16" if native_bf16() else "fp32"
    return precision


def autocast(mode: str):
    """The autocast context of a resolved mode (``bf16`` on CPU, ``amp`` fp16 on CUDA, ``fp32`` none)."""
    if mode == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if mode == "amp":
        return torch.autocast("cuda", dtype=torch.float16)
    return torch.autocast("cpu", enabled=False)
