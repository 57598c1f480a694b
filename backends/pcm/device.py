"""PCM device physics on flat tensors of devices: program-and-verify, drift, 1/f read noise.

A 4R8T cell holds four devices, ``[P_a, P_b, N_a, N_b]``: a weight uses the pair of its sign
(two devices in parallel, each set to half the polarity's target conductance), the other pair is
RESET (modelled as zero conductance). The published fits (``config.py``) describe the conductance
a polarity presents to the bitline. We keep the polarity's statistics equal to the fit while each
device carries its own state:

* programming error: each device ends with an independent error of σ_prog(x)/√2, so the sum of
  the pair has σ_prog(x);
* drift exponent: the pair's mean ν̄ ~ |N(μ_ν(x), σ_ν(x))| as published; the devices get
  ν̄ ± d with d ~ N(0, σ_ν(x)) — exactly what two independent devices of spread √2·σ_ν give,
  conditioned on their mean;
* read noise: each device has σ = √2·Q_s(x)·G·√ln((t + t_read)/(2 t_read)), so the pair of two
  equal halves has the published σ = Q_s·G·√ln(...).

Time convention (as aihwkit's): a device's age ``a`` counts from the end of its programming; the
fits' first read is at t0 after it, so the device is read at t = a + t0, G(a) = G_prog·(t/t0)^(−ν)
and the read noise uses that t. At ``a = 0`` a device holds exactly its programmed conductance.
"""

from __future__ import annotations

import math

import torch

from backends.pcm.config import DevicePreset, PCMConfig
from nmhw.errors import StateError

DEVICES_PER_POLARITY = 2
_SQRT2 = math.sqrt(2.0)


def program_and_verify(
    target_uS: torch.Tensor,
    x: torch.Tensor,
    preset: DevicePreset,
    cfg: PCMConfig,
    gen: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Program devices to ``target_uS`` (one device each); ``x`` is their polarity's G/g_max.

    Each device is RESET, then receives SET pulses; a pulse closes on average ``pulse_gain`` of
    the remaining error with a relative spread ``pulse_spread`` (the stochastic device response).
    A verify read follows every pulse and the device stops once within ``verify_tolerance_uS``
    or when ``max_pulses`` are spent. Afterwards the device relaxes until its first read at t0;
    the relaxation is drawn so that the total error has the published variance
    (σ_prog(x)/√2)², given that a converged residual is ≈ uniform in the window (variance tol²/3).
    Returns the programmed conductances, the pulses per device (RESET included) and a mask of
    the devices that ran out of budget outside the window.
    """
    tol = cfg.verify_tolerance_uS
    g = torch.zeros_like(target_uS)
    pulses = torch.ones_like(target_uS)  # the RESET pulse
    active = (target_uS - g).abs() > tol
    for _ in range(cfg.max_pulses):
        if not bool(active.any()):
            break
        response = 1.0 + cfg.pulse_spread * torch.randn(g.shape, generator=gen, device=g.device)
        step = cfg.pulse_gain * (target_uS - g) * response
        g = torch.where(active, (g + step).clamp_min(0.0), g)
        pulses += active
        active = (target_uS - g).abs() > tol
    sigma = preset.prog_sigma_uS(x) * (cfg.prog_noise_scale / _SQRT2)
    relax = (sigma.square() - tol * tol / 3.0).clamp_min(0.0).sqrt()
    g = (g + relax * torch.randn(g.shape, generator=gen, device=g.device)).clamp_min(0.0)
    return g, pulses, active


def draw_nu(
    x: torch.Tensor, preset: DevicePreset, cfg: PCMConfig, gen: torch.Generator
) -> torch.Tensor:
    """Drift exponents of the two devices of polarities at ``x``: shape (2, *x.shape)."""
    state = x if cfg.nu_state_x is None else torch.full_like(x, cfg.nu_state_x)
    mu, sd = preset.nu_mean(state), preset.nu_std(state) * cfg.nu_spread_scale
    z = torch.randn((2, *x.shape), generator=gen, device=x.device)
    pair = (mu + sd * z[0]).abs()
    split = sd * z[1]
    return (torch.stack((pair + split, pair - split)).clamp_min(0.0)) * cfg.drift_scale


def drift_factor(age_s: torch.Tensor, nu: torch.Tensor, preset: DevicePreset) -> torch.Tensor:
    """(t/t0)^(−ν) with t = age + t0."""
    log_t = torch.log1p(age_s / preset.t0_s).to(nu.dtype)
    return torch.exp(-nu * log_t)


def read_sigma_uS(
    g_now_uS: torch.Tensor,
    x_prog: torch.Tensor,
    age_s: torch.Tensor,
    preset: DevicePreset,
    cfg: PCMConfig,
) -> torch.Tensor:
    """Per-device 1/f read-noise σ at the current age (fresh on every read)."""
    t = age_s + preset.t0_s
    # log(a) − log(b), not log(a / b): the quotient overflows for ages near the clock's limit.
    growth = torch.log(t + preset.t_read_s) - math.log(2.0 * preset.t_read_s)
    growth = growth.sqrt().to(g_now_uS.dtype)
    return (_SQRT2 * cfg.read_noise_scale) * preset.read_q(x_prog) * g_now_uS * growth


def check_state(tensors: dict[str, torch.Tensor], time_s: float) -> None:
    """Refuse a saved state's device tensors unless programming and ``drift_correct`` could have
    made them (finite ones: the core checks that): anything else computes NaN or nonsense."""
    at = tensors["programmed_at_s"]
    bounds = {
        "g_prog_uS": (tensors["g_prog_uS"] >= 0, ">= 0"),
        "nu": (tensors["nu"] >= 0, ">= 0"),
        "programmed_at_s": ((at >= 0) & (at <= time_s), f"in [0, time_s] = [0, {time_s:g}]"),
        "w_scale": (tensors["w_scale"] > 0, "> 0"),
        "col_gain": (tensors["col_gain"] > 0, "> 0"),
    }
    for name, (ok, allowed) in bounds.items():
        if not bool(ok.all()):
            raise StateError(f"state tensor {name!r} must hold values {allowed}")
