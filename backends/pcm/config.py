"""Device presets (published PCM statistics) and the frozen ``pcm`` core config.

A preset holds one published fit of PCM device statistics, exactly as IBM's aihwkit ships it:

* ``PCMLIKE`` — Joshi et al. 2020, Nat. Commun. 11:2473 (≈1 M devices), aihwkit
  ``PCMLikeNoiseModel``;
* ``HERMES`` — the IBM HERMES Project chip, two devices per polarity (Le Gallo et al. 2023,
  Nat. Electron.; Khaddam-Aljameh et al. 2022, JSSC), aihwkit ``HermesNoiseModel(num_devices=2)``.

Every fit is a function of ``x = G / g_max`` where ``G`` is the conductance one polarity presents
to the bitline (what aihwkit calls one conductance of a pair). ``backends/pcm/device.py`` spreads
it over the two devices of a polarity so that the polarity keeps the published statistics.
"""

from __future__ import annotations

import abc
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

from nmhw import CoreConfig

_ZERO_CLIP = 1e-7  # aihwkit's floor on x before taking logarithms

DAC_BITS = 8
"""Signed pulse-width-modulated input resolution."""

ADC_BITS = 8
"""Output resolution after the local digital unit."""


class DevicePreset(BaseModel):
    """Constants of one published fit; the state-dependent laws are the methods."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    g_max_uS: float = Field(description="conductance of a fully SET polarity")
    t0_s: float = Field(description="time of the first read after programming (drift reference)")
    t_read_s: float = Field(description="read duration in the 1/f noise law")
    prog_coeffs_uS: tuple[float, ...] = Field(description="σ_prog = Σ c_k x^k in µS")

    def prog_sigma_uS(self, x: torch.Tensor) -> torch.Tensor:
        """Spread of a polarity's conductance after program-and-verify, at the first read t0."""
        sigma = torch.zeros_like(x)
        for c in reversed(self.prog_coeffs_uS):  # Horner
            sigma = sigma * x + c
        return sigma

    @abc.abstractmethod
    def nu_mean(self, x: torch.Tensor) -> torch.Tensor:
        """Mean drift exponent of a polarity programmed to ``x``."""

    @abc.abstractmethod
    def nu_std(self, x: torch.Tensor) -> torch.Tensor:
        """Device-to-device spread of the drift exponent."""

    @abc.abstractmethod
    def read_q(self, x: torch.Tensor) -> torch.Tensor:
        """Q_s: relative 1/f read-noise amplitude per √(log time)."""


class PCMLikePreset(DevicePreset):
    """Joshi et al. 2020 / aihwkit ``PCMLikeNoiseModel``."""

    def nu_mean(self, x):
        lx = torch.log(x.clamp_min(_ZERO_CLIP))
        return (-0.0155 * lx + 0.0244).clamp(0.049, 0.1)

    def nu_std(self, x):
        lx = torch.log(x.clamp_min(_ZERO_CLIP))
        return (-0.0125 * lx - 0.0059).clamp(0.008, 0.045)

    def read_q(self, x):
        return (0.0088 / x.pow(0.65).clamp_min(1e-3)).clamp_max(0.2)


class HermesPreset(DevicePreset):
    """HERMES chip, two devices per polarity / aihwkit ``HermesNoiseModel(num_devices=2)``."""

    def nu_mean(self, x):
        xc = x.clamp_min(_ZERO_CLIP)
        low = (-0.0387 * torch.log(xc) - 0.0182).clamp(0.072, 0.13)
        high = -0.0436 * xc**2 - 0.0126 * xc + 0.0736
        return torch.where(xc < 0.0945, low, high)

    def nu_std(self, x):
        xc = x.clamp_min(_ZERO_CLIP)
        low = (-0.0117 * torch.log(xc) - 0.0057).clamp(0.0091, 0.04)
        high = -0.0118 * xc**2 + 0.0093 * xc + 0.0073
        return torch.where(xc < 0.3055, low, high)

    def read_q(self, x):
        xc = x.clamp_min(_ZERO_CLIP)
        low = (-0.0117 * torch.log(xc) - 0.0069).clamp(0.015, 0.04)
        high = 0.0069 * xc**3 - 0.0280 * xc**2 + 0.0211 * xc + 0.0123
        return torch.where(xc < 0.16, low, high)


PCMLIKE = PCMLikePreset(
    name="pcmlike",
    g_max_uS=25.0,
    t0_s=20.0,
    t_read_s=250e-9,
    prog_coeffs_uS=(0.26348, 1.9650, -1.1731),
)
HERMES = HermesPreset(
    name="hermes",
    g_max_uS=20.7,
    t0_s=300.0,
    t_read_s=512e-9,
    prog_coeffs_uS=(0.16603222, 4.71806468, -8.48101252, 4.68961419),
)
PRESETS: dict[str, DevicePreset] = {p.name: p for p in (PCMLIKE, HERMES)}


class PCMConfig(CoreConfig):
    """Settings of a ``pcm`` core; device statistics come from ``preset``."""

    preset: Literal["pcmlike", "hermes"] = Field("hermes", description="published device fit")
    mvm_phases: Literal[1, 4] = Field(
        4, description="4: x+G+, x-G+, x+G-, x-G- read with one voltage polarity; 1: one cycle"
    )
    one_phase_asymmetry: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="relative conductance loss of devices read with reversed polarity "
        "(1-phase only)",
    )
    input_scaling: Literal["fixed", "dynamic"] = Field(
        "fixed", description="fixed: DAC full scale is ±1, clip outside; dynamic: per-vector max|x|"
    )
    array_dtype: Literal["auto", "float32", "bfloat16"] = Field(
        "auto",
        description="precision of the array products (see backends/pcm/core.py): auto = "
        "bfloat16 where native and the batch is large, else float32",
    )
    read_noise_draws: Literal["auto", "table", "fresh"] = Field(
        "auto",
        description="table: each MVM takes its normal draws from a window at a random "
        "offset of a per-core table (see backends/pcm/noise.py); fresh: new torch.randn draws; "
        "auto: table on CPU, where torch's serial normal generator would dominate an MVM, "
        "else fresh",
    )
    adc_headroom: float = Field(
        4.0, gt=0.0, description="ADC full scale of a column = this × the column's target 2-norm"
    )
    verify_tolerance_uS: float = Field(0.05, gt=0.0, description="program-and-verify stop window")
    max_pulses: int = Field(20, ge=1, le=1000, description="SET-pulse budget per device")
    pulse_gain: float = Field(
        0.7, gt=0.0, lt=2.0, description="mean fraction of the remaining error one SET pulse closes"
    )
    pulse_spread: float = Field(0.3, ge=0.0, description="relative spread of a pulse's effect")
    prog_noise_scale: float = Field(1.0, ge=0.0, description="multiplies the published σ_prog")
    read_noise_scale: float = Field(1.0, ge=0.0, description="multiplies the 1/f read noise")
    drift_scale: float = Field(1.0, ge=0.0, description="multiplies every drift exponent ν")
    nu_spread_scale: float = Field(
        1.0, ge=0.0, description="multiplies the device-to-device spread σ_ν of the drift exponent"
    )
    nu_state_x: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        description="draw every device's drift exponent as if its state "
        "were this G/g_max (None: its own state, as published); with nu_spread_scale=0 every "
        "device drifts alike, which a column correction undoes exactly (an ablation)",
    )
    calibration_vectors: int = Field(
        256, ge=8, le=65536, description="random input vectors drift_correct() uses per calibration"
    )

    @property
    def device_preset(self) -> DevicePreset:
        return PRESETS[self.preset]
