"""``pcm``: a phase-change-memory crossbar core (4R8T cells, program-and-verify, drift, 1/f
read noise, 8-bit PWM inputs, 4-phase MVM, 8-bit ADCs, per-column affine drift correction).

Device statistics come from published fits (``preset="hermes"`` or ``"pcmlike"``); see
``docs/pcm.md`` for the model, the constants with their sources and the conventions.
"""

from backends.pcm.config import HERMES, PCMLIKE, PRESETS, DevicePreset, PCMConfig
from backends.pcm.core import PCMCore
from nmhw import hookimpl

__all__ = [
    "HERMES",
    "PCMLIKE",
    "PRESETS",
    "DevicePreset",
    "PCMConfig",
    "PCMCore",
    "nmhw_register_backends",
]


@hookimpl
def nmhw_register_backends():
    return [PCMCore]
