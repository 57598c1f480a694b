"""The MVM layer as the stack sees it: a crossbar matrix and how a layer input drives its rows.

A crossbar computes ``y = x @ M`` with ``M`` of shape (rows = inputs, cols = outputs):

* ``Linear``: ``M = Wᵀ`` (in_features × out_features);
* ``Conv1d``/``Conv2d``: **im2col** — filters flattened to (in_channels·kh·kw) × out_channels,
  input patches unfolded to match at run time, so one output pixel is one MVM;
* a bias is one more row driven by a constant input.

Parsing (``parsing.py``) describes each layer of a model as an :class:`MVMLayer`; the hardware
modules (``runtime.py``) program its matrix and feed it its unfolded inputs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from nmhw.deploy.errors import UnsupportedLayerError


@dataclass(frozen=True, eq=False)
class MVMLayer:
    """One MVM-containing layer: its weights in the software layout and its input geometry."""

    name: str
    op: str  # "linear" | "conv1d" | "conv2d"
    weight: torch.Tensor  # (out, in) or (out, in_channels, *kernel)
    bias: torch.Tensor | None
    stride: tuple[int, ...] = ()
    dilation: tuple[int, ...] = ()
    pad: tuple[int, ...] = ()  # F.pad amounts, last spatial dimension first
    padding_mode: str = "constant"

    @property
    def in_rows(self) -> int:
        """Crossbar rows fed by the layer's inputs (in_features, or in_channels·kh·kw)."""
        return self.weight[0].numel()

    @property
    def rows(self) -> int:
        """Crossbar rows including the bias row."""
        return self.in_rows + (self.bias is not None)

    @property
    def cols(self) -> int:
        return self.weight.shape[0]

    @property
    def kernel_size(self) -> tuple[int, ...]:
        return tuple(self.weight.shape[2:])

    def matrix(
        self, weight: torch.Tensor | None = None, bias: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The crossbar matrix (rows × cols), bias as the last row, in weight units."""
        weight = self.weight if weight is None else weight
        bias = self.bias if bias is None else bias
        m = weight.detach().reshape(weight.shape[0], -1).t().to(torch.float32)
        if bias is not None:
            m = torch.cat([m, bias.detach().reshape(1, -1).to(torch.float32)])
        return m.contiguous()

    def weight_from_matrix(self, matrix: torch.Tensor) -> torch.Tensor:
        """The software-layout weight held in the first ``in_rows`` rows of a crossbar matrix."""
        return matrix[: self.in_rows].t().reshape(self.weight.shape).contiguous()

    def inputs(
        self, x: torch.Tensor
    ) -> tuple[torch.Tensor, Callable[[torch.Tensor], torch.Tensor]]:
        """Crossbar inputs (n_mvms, in_rows) for a layer input ``x``, and how to shape the
        outputs."""
        if self.op == "linear":
            lead = x.shape[:-1]
            return x.reshape(-1, x.shape[-1]), lambda y: y.reshape(*lead, self.cols)
        spatial = x.dim() - 2
        if spatial != len(self.stride):
            raise UnsupportedLayerError(
                f"layer {self.name}: expected a {len(self.stride)}-D feature map, "
                f"got shape {tuple(x.shape)}"
            )
        if any(self.pad):
            x = F.pad(x, self.pad, mode=self.padding_mode)
        one_d = spatial == 1
        if one_d:
            x = x.unsqueeze(2)
        kernel = (1, *self.kernel_size) if one_d else self.kernel_size
        dilation = (1, *self.dilation) if one_d else self.dilation
        stride = (1, *self.stride) if one_d else self.stride
        out_hw = [
            (x.shape[2 + i] - dilation[i] * (kernel[i] - 1) - 1) // stride[i] + 1 for i in range(2)
        ]
        cols = F.unfold(x, kernel, dilation=dilation, stride=stride)  # (N, K, L)
        n = x.shape[0]

        def fold(y: torch.Tensor) -> torch.Tensor:
            y = y.reshape(n, -1, self.cols).transpose(1, 2)
            return y.reshape(n, self.cols, *(out_hw[1:] if one_d else out_hw))

        return cols.transpose(1, 2).reshape(-1, cols.shape[1]), fold
