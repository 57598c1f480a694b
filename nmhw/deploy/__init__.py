"""The deployment stack: load → parse → plan → build → rewrite → calibrate → program → run
(see ``docs/deploy.md``).

L2L code uses :func:`deploy` and the :class:`DeployedChip` it returns; nothing here knows a
concrete backend — planning looks only at each core's ``describe()`` — and nothing here draws:
progress goes to a callback (:class:`ProgressEvent`), the report is data.
"""

from nmhw.deploy.chip import AgeReport, DeployedChip
from nmhw.deploy.errors import DeployError, MappingError, ModelLoadError, UnsupportedLayerError
from nmhw.deploy.layers import MVMLayer
from nmhw.deploy.loading import LoadedModel, load_model
from nmhw.deploy.mapping import Fragment, LayerPlan, Mapping, plan_mapping
from nmhw.deploy.pipeline import deploy, load_chip
from nmhw.deploy.progress import OnProgress, ProgressEvent
from nmhw.deploy.runtime import HardwareMVM, LayerProgramReport
from nmhw.deploy.verification import ErrorStats, VerifyReport

__all__ = [
    "AgeReport",
    "DeployError",
    "DeployedChip",
    "ErrorStats",
    "Fragment",
    "HardwareMVM",
    "LayerPlan",
    "LayerProgramReport",
    "LoadedModel",
    "MVMLayer",
    "Mapping",
    "MappingError",
    "ModelLoadError",
    "OnProgress",
    "ProgressEvent",
    "UnsupportedLayerError",
    "VerifyReport",
    "deploy",
    "load_chip",
    "load_model",
    "plan_mapping",
]
