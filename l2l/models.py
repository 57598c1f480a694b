"""The study's reference networks, as plain PyTorch modules (SPEC §3, §3a)."""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

OMNIGLOT_CHANNELS = 56
"""Filters per conv block: MAML's 64 reduced to 56 so the network fits two 256 × 256 cores."""


class NetworkConfig(BaseModel):
    """What the Omniglot network computes beyond its weights. The defaults are the project's
    own models; weights trained elsewhere (the authors' TensorFlow code) record theirs, so the
    same module runs both."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    conv_bias: bool = Field(
        True, description="convs carry a bias (one more crossbar row each); the authors' have none"
    )
    batch_norm_eps: float = Field(
        1e-5, gt=0, lt=1, description="ε of the batch norms: PyTorch's 1e-5, or Keras' 1e-3"
    )


class OmniglotCNN(nn.Module):
    """4 × [3×3 conv stride 2 (+bias) → ReLU → batch norm], global max pool, dense head.

    Batch norm has no affine parameters and always normalises with the current batch's
    statistics (transductive per task, also at test time), as in the authors' implementation.
    The head has no bias; only it adapts in the inner loop. On the chip the convs take
    10 + 3 × 505 rows (im2col with a bias row) and the head 56: 85,680 weights = 342,720
    devices (without conv biases, ``conv_bias=False``: 9 + 3 × 504 rows). ``conv_bias`` and
    ``batch_norm_eps`` are the :class:`NetworkConfig` fields.
    """

    def __init__(
        self,
        ways: int = 5,
        channels: int = OMNIGLOT_CHANNELS,
        in_channels: int = 1,
        *,
        conv_bias: bool = True,
        batch_norm_eps: float = 1e-5,
    ) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        for i in range(4):
            blocks += [
                nn.Conv2d(
                    in_channels if i == 0 else channels,
                    channels,
                    3,
                    stride=2,
                    padding=1,
                    bias=conv_bias,
                ),
                nn.ReLU(),
                nn.BatchNorm2d(
                    channels, eps=batch_norm_eps, affine=False, track_running_stats=False
                ),
            ]
        self.features = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveMaxPool2d(1)
        self.head = nn.Linear(channels, ways, bias=False)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    @classmethod
    def from_config(cls, network: NetworkConfig, ways: int = 5) -> OmniglotCNN:
        return cls(ways=ways, **network.model_dump())

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The 56 max-pooled features h that the dense head (and the delta rule) sees."""
        return self.pool(self.features(x)).flatten(1)

    def embed_groups(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`embed` of many batches at once: (groups, n, C, H, W) → (groups, n, 56), each
        group normalised with its own batch statistics — the same numbers as one ``embed`` call
        per group, to float rounding. The convs run once for all groups, in ``channels_last``
        (oneDNN's fast layout here; ``clone`` sets it even for one input channel, where
        ``contiguous`` would keep NCHW strides)."""
        groups, n = x.shape[:2]
        h = x.flatten(0, 1).clone(memory_format=torch.channels_last)
        convs = [m for m in self.features if isinstance(m, nn.Conv2d)]
        norms = [m for m in self.features if isinstance(m, nn.BatchNorm2d)]
        for conv, norm in zip(convs, norms, strict=True):
            h = group_relu_batch_norm(conv(h), groups, norm.eps)
        return self.pool(h).view(groups, n, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.embed(x))


@torch.no_grad()
def rescale_conv_channels(model: OmniglotCNN, *, limit: float, quantile: float) -> None:
    """Scale each conv output channel (weights and bias together) so that the ``quantile`` of its
    |weights| sits at ``limit``: how a float model is laid onto a fixed weight grid (the 4-bit
    levels) before quantisation-aware fine-tuning. The network computes the same function —
    ReLU commutes with a positive scale and the following batch norm removes it — up to batch
    norm's ε. The head is left alone: its scale sets the logits'."""
    for conv in (m for m in model.features if isinstance(m, nn.Conv2d)):
        magnitude = conv.weight.abs().flatten(1)
        scale = limit / torch.quantile(magnitude, quantile, dim=1).clamp_min(1e-12)
        conv.weight.mul_(scale.view(-1, 1, 1, 1))
        if conv.bias is not None:
            conv.bias.mul_(scale)


def group_relu_batch_norm(h: torch.Tensor, groups: int, eps: float) -> torch.Tensor:
    """ReLU, then batch norm without affine parameters, on ``groups`` consecutive equal batches
    of ``h`` (N, C, H, W), each normalised with its own (biased) batch statistics, as
    ``nn.ReLU`` followed by ``nn.BatchNorm2d`` in training mode does for one batch. Works on the
    NHWC view, so a ``channels_last`` input needs no copy and the output keeps that layout.
    (PyTorch's own channels-last batch-norm kernel is faster but accumulates carelessly: its
    features are ~10× further from a float64 reference than the NCHW kernel's, too far from the
    per-task loop's gradients.)"""
    return _GroupReluBatchNorm.apply(h, groups, eps)


def _groups_view(t: torch.Tensor, groups: int) -> torch.Tensor:
    """(N, C, H, W) → (groups, N / groups · H · W, C): a view of a ``channels_last`` tensor
    (of any other, a copy)."""
    return t.permute(0, 2, 3, 1).reshape(groups, -1, t.shape[1])


class _GroupReluBatchNorm(torch.autograd.Function):
    """ReLU and batch norm as one autograd node (outside the convs the body is bound by memory
    traffic). Statistics of the (groups, L, C) view in two passes (mean, then the centred sum
    of squares; float32 accumulation: features within ~2× the NCHW kernel's rounding error,
    which accumulates in float64 at 15× the cost). The hand-written backward — the standard
    dx = (dy − mean(dy) − ŷ·mean(dy·ŷ)) / σ, masked where the saved conv output is ≤ 0 —
    computes in one fresh tensor, in place, where separate ReLU and batch-norm nodes allocated
    three. Differentiable once: when only the head adapts the body is never differentiated
    twice; full-network MAML takes the generic path with ``nn.BatchNorm2d``."""

    @staticmethod
    def forward(ctx, h: torch.Tensor, groups: int, eps: float) -> torch.Tensor:
        y = h.relu().contiguous(memory_format=torch.channels_last)  # so that v is a view
        v = _groups_view(y, groups)
        v.sub_(v.mean(dim=1, keepdim=True))
        scale = torch.rsqrt(torch.linalg.vecdot(v, v, dim=1).unsqueeze(1) / v.shape[1] + eps)
        v.mul_(scale)
        ctx.groups = groups
        ctx.save_for_backward(h, y, scale)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dy: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        h, y, scale = ctx.saved_tensors
        dy_v, y_v = _groups_view(dy, ctx.groups), _groups_view(y, ctx.groups)
        dx = torch.mul(dy, y, out=torch.empty_like(y))  # dy·ŷ, then overwritten by dx
        dx_v = _groups_view(dx, ctx.groups)
        mean_dy_y = dx_v.mean(dim=1, keepdim=True)
        mean_dy = dy_v.mean(dim=1, keepdim=True)
        torch.addcmul(-mean_dy * scale, y_v, -mean_dy_y * scale, out=dx_v)
        dx_v.addcmul_(dy_v, scale)
        return torch.ops.aten.threshold_backward.grad_input(dx, h, 0, grad_input=dx), None, None


def omniglot_cnn(ways: int = 5) -> OmniglotCNN:
    """Factory for ``--model l2l.models:omniglot_cnn``."""
    return OmniglotCNN(ways=ways)
