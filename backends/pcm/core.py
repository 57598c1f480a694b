"""``PCMCore``: one PCM crossbar core as the chip computes with it.

Weight ↔ conductance: each programmed block maps, per column, its largest |w| to g_max (the
column's weight scale ``s``); a cell stores ``|w|/s·g_max`` on the pair of its sign. The scale is
kept per cell (the scale of the block that last wrote it), so blocks sharing a bitline keep their
own mapping and re-programming some cells never disturbs the others.

MVM (``x`` in weight units → ``y ≈ x @ W``):

1. DAC: signed 8-bit PWM codes ``q = round(127·x/σ_in)``; ``σ_in = 1`` with ``input_scaling=
   "fixed"`` (clip to the ±1 full scale) or ``max|x|`` per vector with ``"dynamic"`` (no clipping,
   the output is multiplied back digitally).
2. Array: ``q @ G_eff(t)`` with the drifted conductances of every device. In 4-phase mode the
   four one-signed products are read with one voltage polarity and combined digitally; in 1-phase
   mode devices read with reversed polarity lose ``one_phase_asymmetry`` of their current.
   Read noise is independent per device and per vector; summed over a column it is Gaussian with
   variance ``Σ_i q_i² Σ_dev σ_dev,ij²``, so it is added at the output with exactly that variance
   (one extra matmul of ``q²`` with the cached variance matrix instead of a 256 × 256 draw per
   vector; both products run as one batched matmul).
   The standard normal draws that scale it come from ``noise.py`` (fresh, or windows of a
   per-core table on CPU, where torch's serial generator would dominate an MVM).
   Precision of that arithmetic (``array_dtype``): DAC codes are integers ≤ 127, exact in
   bfloat16, and bfloat16 holds each effective weight to 0.4 % (8 significant bits), far below
   the 3–10 % programming noise of the devices, so ``"auto"`` multiplies in bfloat16 (float32
   accumulation) wherever that is native — CUDA, or a CPU with AMX/AVX512-BF16 — for batches of
   at least ``BF16_MIN_BATCH`` vectors, and in float32 otherwise. The products come back in
   bfloat16 too, which rounds each column sum to 8 significant bits: at most ¼ ADC code at full
   scale, below the ADC's own rounding.
3. ADC: 8-bit signed, full scale ``adc_headroom·‖target[:, j]‖₂ / output_gain[j]`` per column
   (``set_output_gain``, which ``nmhw.deploy`` calibrates on data), clip and round; we
   quantise the digitally combined count once per column (the per-phase split is not modelled).
4. Local digital unit: per-column affine correction ``gain·code·lsb + offset`` (8-bit output
   levels), re-estimated by ``drift_correct()`` from calibration MVMs against ``self.target``.
   Programming into a corrected column keeps the correction right for fresh cells (left
   alone, a correction fitted to aged devices scales fresh ones up, about 2× after a year):
   where the column keeps other cells, aged, the new ones are programmed to ``1/gain`` of their
   level, where the aged ones have drifted to, so the one correction fits both; where the
   write leaves the column only fresh cells, the column gets a fresh column's correction, none
   (a re-fit would only add its estimation noise: per-column offsets that nothing downstream
   removes). The unit knows all it needs: which cells it writes and each column's gain.
   (Matched at programming time: from then on the fresh cells drift faster than the aged
   ones, until the next ``drift_correct()``.)

On CPU steps 1, 3 and 4 run as fused numba kernels (``kernels.py``), one pass each; the torch
ops here do the same arithmetic on CUDA and for the 1-phase asymmetry.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from backends.pcm import cost, device, kernels
from backends.pcm.config import ADC_BITS, DAC_BITS, PCMConfig
from backends.pcm.noise import ReadNoiseDraws
from nmhw import SimulatedCore
from nmhw.core import check_batch, check_gain, check_region
from nmhw.logs import get_logger
from nmhw.precision import native_bf16

log = get_logger(__name__)

DAC_MAX = 2 ** (DAC_BITS - 1) - 1
ADC_MAX = 2 ** (ADC_BITS - 1) - 1
MVM_CHUNK = 1024
"""Vectors per pass through the DAC → array → ADC chain: large batches go in chunks that stay in
cache."""
BF16_MIN_BATCH = 32
"""Below this many vectors per call the float32 product is as fast or faster on CPU (oneDNN's
bfloat16 setup outweighs what it saves)."""


@dataclass(frozen=True)
class _Array:
    """The devices as they read at one clock value, in weight units: what output gains leave alone
    (so trying gains, as ``nmhw.deploy`` calibration does, recomputes none of the drift)."""

    key: tuple[float, int]
    weights: torch.Tensor  # per cell
    variance: torch.Tensor  # read-noise variance, weight units², per cell
    pos: torch.Tensor | None  # positive-pair part of weights (1-phase asymmetry only)
    neg: torch.Tensor | None
    target_norm: torch.Tensor  # per column: the ADC's full scale at output gain 1 / headroom


@dataclass(frozen=True)
class _Effective:
    """The array as it reads at one clock value and output gain, in DAC-code → ADC-code units."""

    key: tuple[float, int, int]
    weights: torch.Tensor  # weight units, per cell
    variance: torch.Tensor  # read-noise variance, weight units², per cell
    codes: (
        torch.Tensor
    )  # (2, rows, cols): weights / (DAC_MAX · lsb) and variance / (DAC_MAX · lsb)²
    pos_codes: torch.Tensor | None  # positive-pair part of codes[0] (1-phase asymmetry only)
    neg_codes: torch.Tensor | None
    lsb: torch.Tensor  # ADC step per column, weight units
    out_gain: torch.Tensor  # lsb × the local digital unit's per-column gain
    out_offset: torch.Tensor
    blocks: dict = field(default_factory=dict)  # (rows, cols, dtype, parts) → contiguous codes

    def block(self, rows: slice, cols: slice, dtype: torch.dtype, parts: int) -> torch.Tensor:
        """``codes[:parts]`` over a region, contiguous and in ``dtype`` (cached: deployments reuse
        regions)."""
        key = (rows.start, rows.stop, cols.start, cols.stop, dtype, parts)
        if key not in self.blocks:
            self.blocks[key] = self.codes[:parts, rows, cols].to(dtype).contiguous()
        return self.blocks[key]


class PCMCore(SimulatedCore):
    """Phase-change-memory crossbar: 4R8T cells, program-and-verify, drift, 1/f noise, 8-bit I/O."""

    name = "pcm"
    Config = PCMConfig
    state_tensors = ("g_prog_uS", "nu", "programmed_at_s", "w_scale", "col_gain", "col_offset")

    def __init__(self, config: PCMConfig | None = None, *, seed: int | None = None) -> None:
        super().__init__(config, seed=seed)
        self.preset = self.config.device_preset
        devices = (4, *self.shape)  # [P_a, P_b, N_a, N_b]
        kw = {"device": self.device}
        self.g_prog_uS = torch.zeros(devices, dtype=torch.float32, **kw)
        self.nu = torch.zeros(devices, dtype=torch.float32, **kw)
        self.programmed_at_s = torch.zeros(devices, dtype=torch.float64, **kw)
        self.w_scale = torch.ones(self.shape, dtype=torch.float32, **kw)
        self.col_gain = torch.ones(self.config.cols, dtype=torch.float32, **kw)
        self.col_offset = torch.zeros(self.config.cols, dtype=torch.float32, **kw)
        self._version = 0  # bumped by whatever changes the devices or the column correction
        self._gain_version = 0  # bumped by output gains
        self._array: _Array | None = None
        self._cache: _Effective | None = None
        on_cpu = torch.device(self.device).type == "cpu"
        self._standard_normal = self._noise_draws()
        asymmetric = self.config.mvm_phases == 1 and self.config.one_phase_asymmetry > 0
        self._fused = on_cpu and not asymmetric  # DAC and ADC in one pass each (kernels.py)

    def describe(self):
        """The study's 4 effective weight bits, the 8-bit DAC and ADC, and drift."""
        return self.make_description(
            weight_bits=4, input_bits=DAC_BITS, output_bits=ADC_BITS, drifts=True
        )

    # ------------------------------------------------------------------ programming
    def _program(self, weights, rows, cols, mask):
        cfg, p = self.config, self.preset
        scale = weights.abs().amax(dim=0, keepdim=True)
        scale = torch.where(scale > 0, scale, torch.ones_like(scale)).expand_as(weights)
        level, matched = self._aged_column_levels(rows, cols, mask)
        w, s, level = weights[mask], scale[mask], level.expand_as(weights)[mask]
        on = w != 0
        x = (w[on].abs() / s[on] * level[on]).clamp_max(1.0)
        half = (x * (p.g_max_uS / device.DEVICES_PER_POLARITY)).repeat(device.DEVICES_PER_POLARITY)
        g_pair, pulses, unconverged = device.program_and_verify(
            half, x.repeat(2), p, cfg, self.generator
        )
        g_pair = g_pair.view(2, -1)
        nu_pair = device.draw_nu(x, p, cfg, self.generator)

        n = w.numel()
        g4 = torch.zeros((4, n), dtype=torch.float32, device=self.device)
        nu4 = torch.zeros_like(g4)
        positive = w[on] > 0
        for first, sel in ((0, positive), (2, ~positive)):
            idx = on.nonzero().squeeze(1)[sel]
            g4[first : first + 2, idx] = g_pair[:, sel]
            nu4[first : first + 2, idx] = nu_pair[:, sel]
        self.g_prog_uS[:, rows, cols][:, mask] = g4
        self.nu[:, rows, cols][:, mask] = nu4
        self.programmed_at_s[:, rows, cols][:, mask] = self.time_s
        self.w_scale[rows, cols][mask] = s
        fresh = mask.any(dim=0) & ~matched  # now fresh through and through: a fresh correction
        gain, offset = self.col_gain[cols], self.col_offset[cols]
        self.col_gain[cols] = torch.where(fresh, torch.ones_like(gain), gain)
        self.col_offset[cols] = torch.where(fresh, torch.zeros_like(offset), offset)
        self._version += 1

        resets = 2 * int(on.sum()) + 4 * int((~on).sum())  # the pairs left in RESET
        return cost.program_counters(int(pulses.sum()) + resets, int(unconverged.sum()))

    def _aged_column_levels(self, rows, cols, mask) -> tuple[torch.Tensor, torch.Tensor]:
        """Per column of the block: the level fresh cells are programmed to, and whether it
        matches them to aged neighbours — ``1/gain`` of a corrected column that keeps cells
        this write leaves as they are (so the column's one correction fits old and new
        alike), else 1 (the column then holds only fresh cells and loses its correction)."""
        corrected = (self.col_gain[cols] != 1) | (self.col_offset[cols] != 0)
        held = self.programmed[:, cols] & (self.target[:, cols] != 0)
        held[rows] &= ~mask
        matched = corrected & held.any(dim=0)
        ones = torch.ones_like(self.col_gain[cols])
        return torch.where(matched, ones / self.col_gain[cols], ones).unsqueeze(0), matched

    def _set_output_gain(self, gain, cols):
        super()._set_output_gain(gain, cols)
        self._gain_version += 1  # the ADC steps change, the devices do not

    # ------------------------------------------------------------------ the array now
    def _array_now(self) -> _Array:
        key = (self.time_s, self._version)
        if self._array is not None and self._array.key == key:
            return self._array
        p, cfg = self.preset, self.config
        age = (self.time_s - self.programmed_at_s).clamp_min(0.0)
        g_now = self.g_prog_uS * device.drift_factor(age, self.nu, p)
        pol = (
            self.g_prog_uS.view(2, 2, *self.shape).sum(1) / p.g_max_uS
        )  # programmed x per polarity
        x_dev = pol.repeat_interleave(2, dim=0)
        sigma = device.read_sigma_uS(g_now, x_dev, age, p, cfg)
        to_w = self.w_scale / p.g_max_uS
        pos, neg = (g_now[0] + g_now[1]) * to_w, (g_now[2] + g_now[3]) * to_w
        asym = cfg.mvm_phases == 1 and cfg.one_phase_asymmetry > 0
        self._array = _Array(
            key=key,
            weights=pos - neg,
            variance=sigma.square().sum(0) * to_w.square(),
            pos=pos if asym else None,
            neg=neg if asym else None,
            target_norm=torch.linalg.vector_norm(self.target, dim=0),
        )
        return self._array

    def _effective(self) -> _Effective:
        key = (self.time_s, self._version, self._gain_version)
        if self._cache is not None and self._cache.key == key:
            return self._cache
        array = self._array_now()
        full_scale = self.config.adc_headroom * array.target_norm / self._output_gain
        lsb = torch.where(full_scale > 0, full_scale, torch.ones_like(full_scale)) / ADC_MAX
        per_code = 1.0 / (DAC_MAX * lsb)
        self._cache = _Effective(
            key=key,
            weights=array.weights,
            variance=array.variance,
            codes=torch.stack((array.weights * per_code, array.variance * per_code.square())),
            pos_codes=None if array.pos is None else array.pos * per_code,
            neg_codes=None if array.neg is None else array.neg * per_code,
            lsb=lsb,
            out_gain=lsb * self.col_gain,
            out_offset=self.col_offset,
        )
        return self._cache

    def _read(self, rows, cols):
        eff = self._effective()
        noise = self._standard_normal((rows.stop - rows.start, cols.stop - cols.start))
        return eff.weights[rows, cols] + eff.variance[rows, cols].sqrt() * noise

    def _noise_draws(self) -> ReadNoiseDraws:
        return ReadNoiseDraws(self.config.read_noise_draws, self.seed, self.generator, self.device)

    # ------------------------------------------------------------------ MVM
    def _dac(self, x: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
        """DAC codes of ``x`` in the array's dtype, stacked with their squares when read noise is
        on (the two rows of the batched array product), and the dynamic input scale if any."""
        dynamic, noisy = self.config.input_scaling == "dynamic", self.config.read_noise_scale != 0
        if self._fused:
            return kernels.dac(x, dtype, dynamic=dynamic, squares=noisy)
        scale = None
        if dynamic:
            scale = x.abs().amax(dim=1, keepdim=True).clamp_min(1e-30)
            q = (x * (DAC_MAX / scale)).round_()
        else:
            q = x.clamp(-1.0, 1.0).mul_(DAC_MAX).round_()
        if not noisy:
            return q.to(dtype).unsqueeze(0), scale
        qq = torch.empty((2, *x.shape), dtype=dtype, device=self.device)
        qq[0] = q  # integers ≤ 127: exact in bfloat16
        torch.mul(q, q, out=qq[1])  # q² ≤ 127² is exact in float32, rounded once in bfloat16
        return qq, scale

    def _array_dtype(self, batch: int) -> torch.dtype:
        choice = self.config.array_dtype
        if choice == "auto":
            fast = batch >= BF16_MIN_BATCH and native_bf16(torch.device(self.device).type)
            return torch.bfloat16 if fast else torch.float32
        return getattr(torch, choice)

    def _readout(self, qq, rows, cols, gain, offset, in_scale, out):
        """Into ``out``: the array product of :meth:`_dac`'s codes with fresh read noise, the
        ADC's integer codes, then ``(code · gain + offset) · in_scale`` per column."""
        eff = self._effective()
        products = torch.bmm(qq, eff.block(rows, cols, qq.dtype, qq.shape[0]))
        noise = self._standard_normal(tuple(products.shape[1:])) if qq.shape[0] == 2 else None
        if self._fused:
            return kernels.readout(products, noise, gain, offset, in_scale, out=out)
        products = products.float()
        y = products[0]
        if eff.pos_codes is not None:  # 1-phase: reversed-polarity products conduct less
            a, q = self.config.one_phase_asymmetry, qq[0].float()
            y += a * (
                q.clamp_min(0.0) @ eff.neg_codes[rows, cols]
                + (-q).clamp_min(0.0) @ eff.pos_codes[rows, cols]
            )
        if noise is not None:
            y.addcmul_(products[1].sqrt_(), noise)
        torch.addcmul(offset, y.clamp_(-ADC_MAX, ADC_MAX).round_(), gain, out=out)
        return out if in_scale is None else out.mul_(in_scale)

    def _matvec(self, x, rows, cols):
        eff, dtype = self._effective(), self._array_dtype(x.shape[0])
        y = torch.empty((x.shape[0], cols.stop - cols.start), device=self.device)
        offset, gain = eff.out_offset[cols], eff.out_gain[cols]
        for start in range(0, x.shape[0], MVM_CHUNK):  # chunks keep the intermediates in cache
            qq, in_scale = self._dac(x[start : start + MVM_CHUNK], dtype)
            self._readout(qq, rows, cols, gain, offset, in_scale, y[start : start + qq.shape[1]])
        self._count(**cost.mvm_counters(self.config.mvm_phases, x.shape[1], y.shape[1], x.shape[0]))
        return y

    def matvec_at_gains(self, x, gains, *, rows=None, cols=None):
        """The base class's results with one DAC pass and one array product for all gains:
        the gain only narrows the ADC, so the product in ADC codes scales with it (its noise
        variance with its square), and each gain's readout draws its own read noise, the draws
        of ``matvec`` at each gain in turn (results equal to those but for float rounding).
        Counted as one MVM per gain, as the chip would run them."""
        if not self._fused:
            return super().matvec_at_gains(x, gains, rows=rows, cols=cols)
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        xt, squeeze = check_batch(x, rs)
        gains = [check_gain(g, cs).to(self.device) for g in gains]  # as set_output_gain checks
        out_device, xt = xt.device, xt.to(self.device)
        eff, dtype = self._effective(), self._array_dtype(xt.shape[0])
        ratios = [g / self._output_gain[cs] for g in gains]  # per column: new gain / current
        chunks = []  # per chunk: its start, array products and input scale
        for start in range(0, xt.shape[0], MVM_CHUNK):
            qq, in_scale = self._dac(xt[start : start + MVM_CHUNK], dtype)
            chunks.append(
                (start, torch.bmm(qq, eff.block(rs, cs, qq.dtype, qq.shape[0])).float(), in_scale)
            )
        ys = []
        for r in ratios:  # gain by gain, chunk by chunk: the noise draws of matvecs in a loop
            y = torch.empty((xt.shape[0], cs.stop - cs.start), device=self.device)
            for start, products, in_scale in chunks:
                noisy = products.shape[0] == 2
                noise = self._standard_normal(tuple(products.shape[1:])) if noisy else None
                scaled = products * torch.stack((r, r * r))[: products.shape[0], None, :]
                kernels.readout(
                    scaled,
                    noise,
                    eff.out_gain[cs] / r,
                    eff.out_offset[cs],
                    in_scale,
                    out=y[start : start + products.shape[1]],
                )
            ys.append(y)
        n, vectors = len(gains), len(gains) * xt.shape[0]
        counters = cost.mvm_counters(
            self.config.mvm_phases, xt.shape[1], cs.stop - cs.start, vectors
        )
        self._count(mvms=vectors, matvec_calls=n, **counters)
        return [(y[0] if squeeze else y).to(out_device) for y in ys]

    # ------------------------------------------------------------------ drift compensation
    def _drift_correct(self):
        gains = self.output_gain
        # Fitted at the ADC's own range: the calibration's random inputs would clip in a narrowed
        # one. The fit is in weight units, so it holds at any output gain.
        everything = slice(0, self.config.cols)
        self._set_output_gain(torch.ones_like(gains), everything)
        try:
            self._fit_column_correction()
        finally:
            self._set_output_gain(gains, everything)

    def _fit_column_correction(self):
        n = self.config.calibration_vectors
        x = torch.rand((n, self.config.rows), generator=self.generator, device=self.device) * 2 - 1
        full = slice(0, self.config.rows), slice(0, self.config.cols)
        qq, in_scale = self._dac(x, self._array_dtype(n))
        lsb = self._effective().lsb  # raw ADC output in weight units, in those of x if scaled
        raw = torch.empty((n, lsb.numel()), device=self.device)
        self._readout(qq, *full, lsb, torch.zeros_like(lsb), in_scale, raw)
        ideal = x @ self.target
        ideal_c, raw_c = ideal - ideal.mean(0), raw - raw.mean(0)
        var = ideal_c.square().mean(0)
        slope = (ideal_c * raw_c).mean(0) / var.clamp_min(1e-30)
        valid = (var > 0) & (slope > 1e-6)
        intercept = raw.mean(0) - slope * ideal.mean(0)
        self.col_gain = torch.where(valid, 1.0 / slope.clamp_min(1e-6), torch.ones_like(slope))
        self.col_offset = torch.where(valid, -intercept * self.col_gain, torch.zeros_like(slope))
        self._version += 1
        counters = cost.mvm_counters(self.config.mvm_phases, self.config.rows, self.config.cols, n)
        self._count(calibration_mvms=n, **counters)
        log.debug("drift_correct", backend=self.name, time_s=self.time_s, columns=int(valid.sum()))

    def _check_state_tensors(self, tensors, time_s):
        device.check_state(tensors, time_s)

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self._version += 1
        self._standard_normal = self._noise_draws()  # the seed may have changed
