"""Whether this machine multiplies bfloat16 natively: the one probe every bf16 choice asks.

On a CPU without AMX or AVX512-BF16 (an AVX2-only EPYC, say) torch's bfloat16 matmuls fall back
to slow generic kernels — measured 30–40× slower than float32 there — so bf16 is only a speed-up
where this says so.
"""

from __future__ import annotations

import functools

import torch


@functools.cache
def native_bf16(device_type: str = "cpu") -> bool:
    """Whether bfloat16 matmuls are native (fast) on ``device_type``; ``torch.cpu`` has the
    probes."""
    if device_type == "cuda":
        return True
    probes = (
        getattr(torch.cpu, n, None) for n in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    )
    return any(p is not None and p() for p in probes)
