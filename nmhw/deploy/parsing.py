"""Parsing: find every matrix–vector multiplication of a model and turn it into a crossbar matrix.

A crossbar computes ``y = x @ M`` with ``M`` of shape (rows = inputs, cols = outputs). Converters,
looked up in a table keyed by module type (``nn.Module`` models) or by ATen op (``torch.export``
programs, read from their graph), describe each layer as an :class:`MVMLayer`:

* ``Linear``: ``M = Wᵀ`` (in_features × out_features);
* ``Conv1d``/``Conv2d``: **im2col** — filters flattened to (in_channels·kh·kw) × out_channels,
  input patches unfolded to match, so one output pixel is one MVM;
* a bias is one more row driven by a constant input.

The model is then rewritten: each such layer is swapped for a module built by the caller (the
hardware module), everything else stays on the host. Layers with an MVM the stack cannot map
(3-D or transposed or grouped convolutions, recurrent cells, attention, matmuls with stored
weights) are refused by name; matmuls between two activations have no weights to program and
stay on the host.
"""

from __future__ import annotations

import copy
import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import fx, nn

from nmhw.deploy.errors import UnsupportedLayerError
from nmhw.logs import get_logger

log = get_logger(__name__)

aten = torch.ops.aten

SUPPORTED = "Linear, Conv1d and Conv2d (groups=1)"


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
        """Crossbar inputs (n_mvms, in_rows) for a layer input ``x``, and how to shape the outputs."""
        if self.op == "linear":
            lead = x.shape[:-1]
            return x.reshape(-1, x.shape[-1]), lambda y: y.reshape(*lead, self.cols)
        spatial = x.dim() - 2
        if spatial != len(self.stride):
            raise UnsupportedLayerError(
                f"layer {self.name}: expected a {len(self.stride)}-D feature map, got shape {tuple(x.shape)}"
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


# ---------------------------------------------------------------------- converters
def _tuple(value: Any, n: int) -> tuple[int, ...]:
    return tuple(int(v) for v in value) if isinstance(value, (list, tuple)) else (int(value),) * n


def _conv_layer(
    name: str,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    stride: Any = 1,
    padding: Any = 0,
    dilation: Any = 1,
    groups: int = 1,
    padding_mode: str = "zeros",
) -> MVMLayer:
    spatial = weight.dim() - 2
    if spatial not in (1, 2):
        raise UnsupportedLayerError(
            f"layer {name}: a {spatial}-D convolution is not supported; supported: {SUPPORTED}"
        )
    if groups != 1:
        raise UnsupportedLayerError(
            f"layer {name}: grouped convolution (groups={groups}) is not supported; supported: {SUPPORTED}"
        )
    kernel = tuple(weight.shape[2:])
    stride_t, dilation_t = _tuple(stride, spatial), _tuple(dilation, spatial)
    pad: list[int] = []
    for i in reversed(range(spatial)):  # F.pad wants the last dimension first
        if padding == "valid":
            pad += [0, 0]
        elif padding == "same":
            total = dilation_t[i] * (kernel[i] - 1)
            pad += [total // 2, total - total // 2]
        else:
            p = _tuple(padding, spatial)[i]
            pad += [p, p]
    return MVMLayer(
        name=name,
        op=f"conv{spatial}d",
        weight=weight,
        bias=bias,
        stride=stride_t,
        dilation=dilation_t,
        pad=tuple(pad),
        padding_mode="constant" if padding_mode == "zeros" else padding_mode,
    )


def _from_linear(name: str, m: nn.Linear) -> MVMLayer:
    return MVMLayer(name=name, op="linear", weight=m.weight, bias=m.bias)


def _from_conv(name: str, m: nn.Conv1d | nn.Conv2d) -> MVMLayer:
    return _conv_layer(
        name, m.weight, m.bias, m.stride, m.padding, m.dilation, m.groups, m.padding_mode
    )


MODULE_CONVERTERS: dict[type[nn.Module], Callable[[str, Any], MVMLayer]] = {
    nn.Linear: _from_linear,
    nn.Conv1d: _from_conv,
    nn.Conv2d: _from_conv,
}
"""Module type → converter (subclasses match too)."""

REFUSED_MODULES: tuple[type[nn.Module], ...] = (
    nn.Conv3d,
    nn.ConvTranspose1d,
    nn.ConvTranspose2d,
    nn.ConvTranspose3d,
    nn.Bilinear,
    nn.RNNBase,
    nn.RNNCellBase,
    nn.MultiheadAttention,
)
"""Modules with stored MVM weights that have no converter: deploying them is refused."""


def _arg(node: fx.Node, index: int, name: str, default: Any = None) -> Any:
    return node.args[index] if len(node.args) > index else node.kwargs.get(name, default)


def _op_linear(node: fx.Node, fetch: Callable[[Any], Any], name: str) -> MVMLayer:
    return MVMLayer(
        name=name,
        op="linear",
        weight=fetch(_arg(node, 1, "weight")),
        bias=fetch(_arg(node, 2, "bias")),
    )


def _op_conv(node: fx.Node, fetch: Callable[[Any], Any], name: str) -> MVMLayer:
    return _conv_layer(
        name,
        fetch(_arg(node, 1, "weight")),
        fetch(_arg(node, 2, "bias")),
        _arg(node, 3, "stride", 1),
        _arg(node, 4, "padding", 0),
        _arg(node, 5, "dilation", 1),
        _arg(node, 6, "groups", 1),
    )


def _op_convolution(node: fx.Node, fetch: Callable[[Any], Any], name: str) -> MVMLayer:
    if _arg(node, 6, "transposed", False):
        raise UnsupportedLayerError(
            f"layer {name}: transposed convolution is not supported; supported: {SUPPORTED}"
        )
    return _conv_layer(
        name,
        fetch(_arg(node, 1, "weight")),
        fetch(_arg(node, 2, "bias")),
        _arg(node, 3, "stride"),
        _arg(node, 4, "padding"),
        _arg(node, 5, "dilation"),
        _arg(node, 8, "groups", 1),
    )


OP_CONVERTERS: dict[Any, Callable[[fx.Node, Callable[[Any], Any], str], MVMLayer]] = {
    aten.linear: _op_linear,
    aten.conv1d: _op_conv,
    aten.conv2d: _op_conv,
    aten.convolution: _op_convolution,
}
"""ATen op (overload packet) → converter, for ``torch.export`` graphs."""

REFUSED_OPS = {
    aten.conv3d,
    aten.conv_transpose1d,
    aten.conv_transpose2d,
    aten.conv_transpose3d,
    aten.bilinear,
    aten.lstm,
    aten.gru,
    aten.rnn_tanh,
    aten.rnn_relu,
}
"""ATen ops with an MVM that has no converter: refused."""

HOST_MATMUL_OPS = {aten.mm, aten.bmm, aten.matmul, aten.addmm, aten.baddbmm, aten.einsum}
"""Matmuls: refused when an operand is a stored weight, left on the host between activations."""


# ---------------------------------------------------------------------- rewriting
def convert(
    model: nn.Module | torch.export.ExportedProgram,
    build: Callable[[MVMLayer], nn.Module],
) -> tuple[nn.Module, list[MVMLayer]]:
    """A copy of ``model`` with every MVM layer swapped for ``build(layer)``, and the layers in order.

    ``nn.Module`` models keep their structure and submodule names (``features.0``, ``head``);
    a ``torch.export`` program is unflattened back into its module hierarchy first, and each MVM
    op in its graph becomes a call of the built module.
    """
    if isinstance(model, torch.export.ExportedProgram):
        _refuse_training_mode(model)
        with warnings.catch_warnings():  # torch-internal deprecation noise
            warnings.simplefilter("ignore", FutureWarning)
            root: nn.Module = torch.export.unflatten(model)
    elif isinstance(model, nn.Module):
        root = copy.deepcopy(model).eval()  # a chip runs inference: Dropout off, BatchNorm frozen
    else:
        raise UnsupportedLayerError(
            f"cannot deploy a {type(model).__name__}; pass a torch.nn.Module or a torch.export.ExportedProgram"
        )
    layers: list[MVMLayer] = []
    replaced: list[str] = []
    for name, module in list(root.named_modules()):
        if any(name.startswith(prefix + ".") for prefix in replaced):
            continue
        if isinstance(module, REFUSED_MODULES):
            raise UnsupportedLayerError(
                f"layer {name} ({type(module).__name__}) holds an MVM the deploy stack cannot map; "
                f"supported: {SUPPORTED}; replace the layer or keep it off the chip"
            )
        converter = next((c for t, c in MODULE_CONVERTERS.items() if isinstance(module, t)), None)
        if converter is not None:
            layer = _checked(converter(name, module))
            if not name:  # the model is a single layer
                return build(layer), [layer]
            _set_submodule(root, name, build(layer))
            layers.append(layer)
            replaced.append(name)
        elif isinstance(getattr(module, "graph", None), fx.Graph):
            layers += _rewrite_graph(name, module, build)
    if not layers:
        raise UnsupportedLayerError(
            f"the model has no MVM layer to deploy (supported: {SUPPORTED})"
        )
    return root, layers


TRAINING_ARGUMENTS = ("train", "training")
"""The argument by which an ATen op (dropout, batch norm, ...) says it runs in training mode."""


def _refuse_training_mode(program: torch.export.ExportedProgram) -> None:
    """An exported graph keeps the mode it was exported in and cannot be switched to eval as a
    module can; one exported in training mode is refused rather than deployed with Dropout on.
    A batch norm without running statistics uses the batch's in both modes: it passes."""
    for node in program.graph.nodes:
        schema = getattr(node.target, "_schema", None) if node.op == "call_function" else None
        if schema is None:
            continue
        given = dict(zip((a.name for a in schema.arguments), node.args, strict=False)) | node.kwargs
        training = any(given.get(name) is True for name in TRAINING_ARGUMENTS)
        if training and given.get("running_mean", ...) is not None:
            raise UnsupportedLayerError(
                f"{node.name} ({node.target}) runs in training mode: the program was exported "
                "from a model in training mode; call model.eval() before torch.export.export"
            )


def _rewrite_graph(
    prefix: str, module: nn.Module, build: Callable[[MVMLayer], nn.Module]
) -> list[MVMLayer]:
    graph: fx.Graph = module.graph
    mvm_nodes = []
    for node in graph.nodes:
        if node.op != "call_function":
            continue
        packet = getattr(node.target, "overloadpacket", node.target)
        where = f"{prefix + '.' if prefix else ''}{node.name}"
        if packet in REFUSED_OPS:
            raise UnsupportedLayerError(
                f"{where} ({packet}) is an MVM the deploy stack cannot map; supported: {SUPPORTED}"
            )
        if packet in HOST_MATMUL_OPS:
            if any(isinstance(a, fx.Node) and a.op == "get_attr" for a in node.all_input_nodes):
                raise UnsupportedLayerError(
                    f"{where} ({packet}) multiplies by stored weights without a supported layer; "
                    f"express it as {SUPPORTED}"
                )
            log.info("host_matmul", node=where)
        elif packet in OP_CONVERTERS:
            mvm_nodes.append((node, packet))
    layers = []
    for node, packet in mvm_nodes:
        name = (
            prefix
            if len(mvm_nodes) == 1 and prefix
            else f"{prefix + '.' if prefix else ''}{node.name}"
        )

        def fetch(arg: Any, name: str = name) -> torch.Tensor | None:
            if arg is None:
                return None
            if not (isinstance(arg, fx.Node) and arg.op == "get_attr"):
                raise UnsupportedLayerError(
                    f"layer {name}: its weights are computed at run time, so they cannot be programmed onto a crossbar"
                )
            return functools.reduce(getattr, arg.target.split("."), module)

        layer = _checked(OP_CONVERTERS[packet](node, fetch, name))
        attr = f"mvm_{node.name}"
        hw = build(layer)
        module.add_module(attr, hw)
        owner = getattr(module, "graph_module", None)  # an InterpreterModule's codegen twin
        if isinstance(owner, nn.Module) and owner is not module:
            owner.add_module(attr, hw)
        with graph.inserting_before(node):
            call = graph.create_node("call_module", attr, (node.args[0],), name=attr)
        node.replace_all_uses_with(call)
        graph.erase_node(node)
        layers.append(layer)
    if layers:
        graph.eliminate_dead_code()
        graph.lint()
        if hasattr(module, "finalize"):  # torch.export's InterpreterModule
            module.finalize()
        elif isinstance(module, fx.GraphModule):
            module.recompile()
    return layers


def _checked(layer: MVMLayer) -> MVMLayer:
    for what, t in (("weights", layer.weight), ("bias", layer.bias)):
        if t is not None and not bool(torch.isfinite(t.detach()).all()):
            raise UnsupportedLayerError(
                f"layer {layer.name}: its {what} contain NaN or infinite values; fix or retrain the model before deploying"
            )
    return layer


def _set_submodule(root: nn.Module, name: str, module: nn.Module) -> None:
    parent, _, child = name.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, child, module)
