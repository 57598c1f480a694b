"""Fused CPU kernels (numba) for the pcm core's DAC and ADC.

Why: at batch 100 on a 256 × 256 array the torch path spends more time in its dozen small
elementwise passes (clip, scale, round, casts, square root, noise, clip, round, affine), each
a few microseconds and single-threaded below torch's grain size, than in the array product
itself. Here each side is one pass over the batch. The arithmetic is the torch path's, in the
same float32 operations (``core.py`` keeps that path for CUDA and for the 1-phase asymmetry);
arrays in bfloat16 travel as their raw 16-bit patterns, since numpy has no bfloat16.

Serial on purpose: numba's parallel pool is a second OpenMP runtime beside torch's, and on a
loaded machine their spinning threads starve each other (torch's products slowed by more than
an order of magnitude once the pool had started; see docs/pcm.md).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import types
from numba.extending import overload

from backends.pcm.config import ADC_BITS, DAC_BITS

DAC_MAX = np.float32(2 ** (DAC_BITS - 1) - 1)
ADC_MAX = np.float32(2 ** (ADC_BITS - 1) - 1)
_TINY = np.float32(1e-30)
_SHIFT = np.uint32(16)


def _load(a, k, i, j):
    """``a[k, i, j]`` as float32 (a bfloat16 array arrives as uint16 bit patterns)."""


@overload(_load)
def _load_impl(a, k, i, j):
    if a.dtype == types.uint16:  # bfloat16 is the high half of a float32
        return lambda a, k, i, j: np.uint32(np.uint32(a[k, i, j]) << _SHIFT).view(np.float32)
    return lambda a, k, i, j: np.float32(a[k, i, j])


def _store(a, k, i, j, value):
    """``a[k, i, j] = value``, rounded to nearest even when ``a`` holds bfloat16 bit patterns."""


@overload(_store)
def _store_impl(a, k, i, j, value):
    if a.dtype == types.uint16:

        def store(a, k, i, j, value):
            bits = np.float32(value).view(np.uint32)
            odd = (bits >> _SHIFT) & np.uint32(1)
            a[k, i, j] = np.uint16((bits + np.uint32(0x7FFF) + odd) >> _SHIFT)

        return store

    def store_float(a, k, i, j, value):
        a[k, i, j] = value

    return store_float


@numba.njit(cache=True, nogil=True)  # nogil: two pipelined cores overlap
def _dac(x, dynamic, codes, scale):
    for i in range(x.shape[0]):
        to_code = DAC_MAX
        if dynamic:
            peak = _TINY
            for j in range(x.shape[1]):
                peak = max(peak, abs(x[i, j]))
            scale[i] = peak
            to_code = DAC_MAX * (np.float32(1.0) / peak)  # as torch evaluates 127 / scale
        for j in range(x.shape[1]):
            q = np.rint(min(max(x[i, j] * to_code, -DAC_MAX), DAC_MAX))
            _store(codes, 0, i, j, q)
            if codes.shape[0] == 2:
                _store(codes, 1, i, j, q * q)


@numba.njit(cache=True, nogil=True)
def _readout(products, noise, gain, offset, scale, y):
    noisy, dynamic = products.shape[0] == 2, scale.shape[0] > 0
    for i in range(y.shape[0]):
        s = scale[i] if dynamic else np.float32(1.0)
        for j in range(y.shape[1]):
            a = _load(products, 0, i, j)
            if noisy:
                a += np.sqrt(_load(products, 1, i, j)) * noise[i, j]
            a = np.rint(min(max(a, -ADC_MAX), ADC_MAX))
            y[i, j] = (a * gain[j] + offset[j]) * s


def _np(t: torch.Tensor) -> np.ndarray:
    return (t.view(torch.uint16) if t.dtype == torch.bfloat16 else t).numpy()


def dac(
    x: torch.Tensor, dtype: torch.dtype, *, dynamic: bool, squares: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Signed DAC codes of ``x`` (batch, rows) as ``(1 or 2, batch, rows)`` in ``dtype`` — the
    codes, and their squares if ``squares`` — and the per-vector input scale if ``dynamic``."""
    x = x.contiguous()
    codes = torch.empty((1 + squares, *x.shape), dtype=dtype)
    scale = torch.empty((x.shape[0], 1) if dynamic else (0, 1))
    _dac(x.numpy(), dynamic, _np(codes), scale.view(-1).numpy())
    return codes, scale if dynamic else None


def readout(
    products: torch.Tensor,
    noise: torch.Tensor | None,
    gain: torch.Tensor,
    offset: torch.Tensor,
    scale: torch.Tensor | None,
    *,
    out: torch.Tensor,
) -> torch.Tensor:
    """ADC and local digital unit into ``out`` (batch, cols), contiguous rows:
    ``(clip(round(p₀ + √p₁ · noise)) · gain + offset) · scale`` for the array products ``p``
    (1 or 2, batch, cols) of :func:`dac`'s codes."""
    noise_np = np.zeros((0, 0), np.float32) if noise is None else noise.contiguous().numpy()
    scale_np = np.zeros(0, np.float32) if scale is None else scale.view(-1).numpy()
    gain_np, offset_np = gain.contiguous().numpy(), offset.contiguous().numpy()
    _readout(_np(products), noise_np, gain_np, offset_np, scale_np, out.numpy())
    return out
