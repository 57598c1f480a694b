"""Parsing: find every matrix–vector multiplication of a model and describe it as a layer.

Converters, looked up in a table keyed by module type (``nn.Module`` models) or by ATen op
(``torch.export`` programs, read from their graph), describe each layer as an
:class:`~nmhw.deploy.layers.MVMLayer` (Linear, Conv1d, Conv2d; see ``layers.py``). Layers with an
MVM the stack cannot map (3-D or transposed or grouped convolutions, recurrent cells, attention,
matmuls with stored weights) are refused by name; matmuls between two activations have no
weights to program and stay on the host.

:func:`parse` changes nothing: it returns a private copy of the model, its layers in order and
where each sits in the copy, for the layers to be planned onto the cores and their hardware
modules built; ``rewriting.py`` then swaps them in.
"""

from __future__ import annotations

import copy
import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import fx, nn

from nmhw.deploy.errors import UnsupportedLayerError
from nmhw.deploy.layers import MVMLayer
from nmhw.logs import get_logger

log = get_logger(__name__)

aten = torch.ops.aten

SUPPORTED = "Linear, Conv1d and Conv2d (groups=1)"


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
            f"layer {name}: grouped convolution (groups={groups}) is not supported; "
            f"supported: {SUPPORTED}"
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


# ---------------------------------------------------------------------- parsing
@dataclass(frozen=True, eq=False)
class Site:
    """Where a layer sits in the parsed copy: the submodule named like the layer, or (``node``
    set) a call in the graph of the module ``owner``."""

    layer: MVMLayer
    owner: nn.Module | None = None
    node: fx.Node | None = None


@dataclass(frozen=True, eq=False)
class ParsedModel:
    """A model's private copy (eval mode; an exported program unflattened into its module
    hierarchy) and its MVM layers in order, each with its site in the copy."""

    root: nn.Module
    sites: tuple[Site, ...]

    @property
    def layers(self) -> list[MVMLayer]:
        return [site.layer for site in self.sites]


def parse(model: nn.Module | torch.export.ExportedProgram) -> ParsedModel:
    """The MVM layers of ``model`` (the model itself is left alone).

    ``nn.Module`` models keep their structure and submodule names (``features.0``, ``head``);
    a ``torch.export`` program is unflattened back into its module hierarchy first, and each MVM
    op in its graph is a layer.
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
            f"cannot deploy a {type(model).__name__}; "
            "pass a torch.nn.Module or a torch.export.ExportedProgram"
        )
    sites: list[Site] = []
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
            site = Site(_checked(converter(name, module)))
            if not name:  # the model is a single layer
                return ParsedModel(root, (site,))
            sites.append(site)
            replaced.append(name)
        elif isinstance(getattr(module, "graph", None), fx.Graph):
            sites += _graph_sites(name, module)
    if not sites:
        raise UnsupportedLayerError(
            f"the model has no MVM layer to deploy (supported: {SUPPORTED})"
        )
    return ParsedModel(root, tuple(sites))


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


def _graph_sites(prefix: str, module: nn.Module) -> list[Site]:
    """The MVM calls in ``module``'s graph; a graph with one is named like its module."""
    mvm_nodes = []
    for node in module.graph.nodes:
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
    sites = []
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
                    f"layer {name}: its weights are computed at run time, "
                    "so they cannot be programmed onto a crossbar"
                )
            return functools.reduce(getattr, arg.target.split("."), module)

        sites.append(Site(_checked(OP_CONVERTERS[packet](node, fetch, name)), module, node))
    return sites


def _checked(layer: MVMLayer) -> MVMLayer:
    for what, t in (("weights", layer.weight), ("bias", layer.bias)):
        if t is not None and not bool(torch.isfinite(t.detach()).all()):
            raise UnsupportedLayerError(
                f"layer {layer.name}: its {what} contain NaN or infinite values; "
                "fix or retrain the model before deploying"
            )
    return layer
