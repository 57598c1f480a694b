"""Verification: how far the deployed model's outputs are from the software model's on a batch.

Per layer, the deployed model is run twice on the same batch — once with exact host products
(what the software layers compute) and once on the cores — and each MVM layer's outputs are
compared, so a layer's error includes what earlier layers passed on. At the output, the
hardware run is compared with the original software model.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from pydantic import BaseModel, ConfigDict

from nmhw.deploy.loading import batch_slices
from nmhw.deploy.runtime import HardwareMVM
from nmhw.metrics import relative_error


class ErrorStats(BaseModel):
    """``max |a − e|`` and ``‖a − e‖ / ‖e‖`` (Frobenius) of hardware ``a`` against software
    ``e``."""

    model_config = ConfigDict(frozen=True)

    max_abs_error: float
    relative_error: float

    @classmethod
    def between(cls, actual: torch.Tensor, expected: torch.Tensor) -> ErrorStats:
        diff = actual.detach().float() - expected.detach().float()
        return cls(
            max_abs_error=float(diff.abs().max()) if diff.numel() else 0.0,
            relative_error=relative_error(actual, expected),
        )


class VerifyReport(BaseModel):
    """Errors at the output and per MVM layer on a batch of ``batch`` inputs."""

    model_config = ConfigDict(frozen=True)

    batch: int
    max_abs_error: float
    relative_error: float
    layers: dict[str, ErrorStats]


def _to_eval(reference: Callable[[torch.Tensor], torch.Tensor]) -> bool:
    """Put a module in training mode into eval mode, as it is deployed (``parsing.parse``);
    whether it was switched (and is to be switched back)."""
    if not (isinstance(reference, torch.nn.Module) and reference.training):
        return False
    try:
        reference.eval()
    except NotImplementedError:  # a torch.export program's module keeps its exported mode
        return False
    return True


def verify(
    model: torch.nn.Module,
    layers: dict[str, HardwareMVM],
    reference: Callable[[torch.Tensor], torch.Tensor],
    batch: torch.Tensor,
    static_batch: int | None = None,
) -> VerifyReport:
    """Compare the deployed ``model`` (MVM ``layers`` by name) with ``reference`` on ``batch``
    (in pieces of ``static_batch``, for a model exported at that batch size)."""
    pieces = batch_slices(batch, static_batch)
    captured: dict[str, dict[str, list[torch.Tensor]]] = {"software": {}, "hardware": {}}
    mode = {"now": "software"}

    def hook(name):
        return lambda _m, _i, out: (
            captured[mode["now"]].setdefault(name, []).append(out.detach().clone())
        )

    handles = [m.register_forward_hook(hook(name)) for name, m in layers.items()]
    training = _to_eval(reference)
    try:
        with torch.no_grad():
            for m in layers.values():
                m.mode = "software"
            for piece in pieces:
                model(piece)
            for m in layers.values():
                m.mode = "hardware"
            mode["now"] = "hardware"
            out = torch.cat([model(piece) for piece in pieces])
            expected = torch.cat([reference(piece) for piece in pieces])
    finally:
        if training:
            reference.train()
        for m in layers.values():
            m.mode = "hardware"
        for h in handles:
            h.remove()
    at_output = ErrorStats.between(out, expected)
    return VerifyReport(
        batch=int(batch.shape[0]),
        max_abs_error=at_output.max_abs_error,
        relative_error=at_output.relative_error,
        layers={
            n: ErrorStats.between(
                torch.cat(captured["hardware"][n]), torch.cat(captured["software"][n])
            )
            for n in layers
            if n in captured["hardware"]
        },
    )
