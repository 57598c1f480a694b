import pytest
import torch
from torch import nn

from nmhw.deploy import UnsupportedLayerError, deploy
from nmhw.deploy.parsing import parse
from nmhw.deploy.rewriting import rewrite


def layers_of(model):
    return parse(model).layers


def convert(model, build):
    """Parse ``model``, then rewrite it with ``build(layer)`` for each layer (no plan needed)."""
    parsed = parse(model)
    return rewrite(parsed, [build(layer) for layer in parsed.layers]), parsed.layers


def run_on_matrix(layer, x):
    """What a crossbar computes for this layer: im2col inputs @ matrix, bias as a constant row."""
    inputs, fold = layer.inputs(x)
    m = layer.matrix()
    y = inputs @ m[: layer.in_rows]
    if layer.bias is not None:
        y = y + m[layer.in_rows]
    return fold(y)


@pytest.mark.parametrize(
    "module, shape",
    [
        (nn.Linear(7, 3), (4, 7)),
        (nn.Linear(7, 3, bias=False), (2, 5, 7)),
        (nn.Conv2d(3, 5, 3, stride=2, padding=1), (2, 3, 9, 8)),
        (
            nn.Conv2d(2, 4, (3, 2), stride=(1, 2), padding=(2, 0), dilation=(2, 1), bias=False),
            (2, 2, 10, 9),
        ),
        (nn.Conv2d(2, 4, 3, padding="same", padding_mode="reflect"), (1, 2, 7, 7)),
        (nn.Conv2d(2, 4, 4, padding="same", padding_mode="circular"), (1, 2, 8, 8)),
        (nn.Conv1d(3, 6, 5, stride=2, padding=2), (2, 3, 17)),
        (nn.Conv1d(3, 6, 3, padding="valid", padding_mode="replicate"), (2, 3, 11)),
    ],
)
def test_im2col_matrix_reproduces_the_layer(module, shape):
    torch.manual_seed(0)
    if getattr(module, "bias", None) is not None:
        nn.init.uniform_(module.bias, -1, 1)
    (layer,) = layers_of(module)
    x = torch.randn(shape)
    assert layer.rows == module.weight[0].numel() + (module.bias is not None)
    assert layer.cols == module.weight.shape[0]
    torch.testing.assert_close(run_on_matrix(layer, x), module(x), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(layer.weight_from_matrix(layer.matrix()), module.weight.detach())


def test_omniglot_layers_in_order_with_bias_rows(omniglot):
    layers = layers_of(omniglot)
    assert [(layer.name, layer.rows, layer.cols) for layer in layers] == [
        ("features.0", 10, 56),
        ("features.3", 505, 56),
        ("features.6", 505, 56),
        ("features.9", 505, 56),
        ("head", 56, 5),
    ]


def test_swapped_model_keeps_structure_and_leaves_the_original_alone(omniglot):
    marker = nn.Identity()
    new, _ = convert(omniglot, lambda layer: marker)
    assert new.features[0] is marker and new.head is marker
    assert isinstance(omniglot.head, nn.Linear)
    assert isinstance(new.features[2], nn.BatchNorm2d) and hasattr(new, "embed")


def test_parsing_changes_nothing_until_the_rewrite(omniglot, images):
    ep = torch.export.export(omniglot, (images,))
    parsed = parse(ep)
    assert not any(isinstance(m, _Exact) for m in parsed.root.modules())
    with torch.no_grad():  # the copy still computes the model itself
        torch.testing.assert_close(parsed.root(images), omniglot(images))
    new = rewrite(parsed, [_Exact(layer) for layer in parsed.layers])
    assert sum(isinstance(m, _Exact) for m in new.modules()) == 5
    assert new is parsed.root


def test_a_single_layer_model_becomes_its_module():
    marker = nn.Identity()
    new, layers = convert(nn.Linear(3, 2), lambda layer: marker)
    assert new is marker and [layer.name for layer in layers] == [""]


def test_exported_program_is_parsed_from_its_graph(omniglot, images):
    ep = torch.export.export(omniglot, (images,))
    new, layers = convert(ep, lambda layer: _Exact(layer))
    assert [(layer.name, layer.op, layer.rows, layer.cols) for layer in layers] == [
        ("features.0", "conv2d", 10, 56),
        ("features.3", "conv2d", 505, 56),
        ("features.6", "conv2d", 505, 56),
        ("features.9", "conv2d", 505, 56),
        ("head", "linear", 56, 5),
    ]
    torch.testing.assert_close(new(images), omniglot(images), rtol=1e-4, atol=1e-4)


class _Exact(nn.Module):
    def __init__(self, layer):
        super().__init__()
        self.layer = layer

    def forward(self, x):
        return run_on_matrix(self.layer, x)


@pytest.mark.parametrize(
    "module, match",
    [
        (
            nn.Sequential(nn.Conv3d(1, 2, 3)),
            r"layer 0 \(Conv3d\).*supported: Linear, Conv1d and Conv2d",
        ),
        (nn.Sequential(nn.Linear(3, 3), nn.LSTM(3, 4)), r"layer 1 \(LSTM\)"),
        (nn.Sequential(nn.ConvTranspose2d(2, 2, 3)), r"ConvTranspose2d"),
        (nn.Sequential(nn.Conv2d(4, 4, 3, groups=2)), r"grouped convolution \(groups=2\)"),
        (nn.Sequential(nn.ReLU()), r"no MVM layer"),
    ],
)
def test_unsupported_layers_are_named(module, match):
    with pytest.raises(UnsupportedLayerError, match=match):
        layers_of(module)


def test_nan_weights_are_refused():
    model = nn.Sequential(nn.Linear(3, 3), nn.Linear(3, 2))
    with torch.no_grad():
        model[1].weight[0, 0] = float("nan")
    with pytest.raises(UnsupportedLayerError, match=r"layer 1: its weights contain NaN"):
        layers_of(model)


class _Attention(nn.Module):
    def __init__(self):
        super().__init__()
        self.q = nn.Linear(4, 4)
        self.stored = nn.Parameter(torch.randn(4, 4))

    def forward(self, x, use_stored=False):
        q = self.q(x)
        return q @ (self.stored if use_stored else q.transpose(-1, -2))


def test_graph_matmuls_between_activations_stay_on_the_host():
    x, model = torch.randn(2, 4, 4), _Attention()
    new, layers = convert(torch.export.export(model, (x,)), lambda layer: _Exact(layer))
    assert [layer.name for layer in layers] == ["q"]
    torch.testing.assert_close(new(x), model(x))


def test_graph_matmul_with_stored_weights_is_refused():
    x = torch.randn(2, 4, 4)
    with pytest.raises(UnsupportedLayerError, match="multiplies by stored weights"):
        convert(torch.export.export(_Attention(), (x, True)), lambda layer: _Exact(layer))


def _dropout_model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Dropout(0.5), nn.Linear(16, 4))


def test_a_model_in_training_mode_is_deployed_with_its_eval_semantics():
    """Before: Dropout stayed active on the chip (error 0.7-1.15 against eval)."""
    model = _dropout_model()
    assert model.training
    x = torch.rand(32, 8, generator=torch.Generator().manual_seed(1))
    chip = deploy(model, backend="ideal", cores=1)
    try:
        y = chip(x)
        assert torch.equal(y, chip(x))
        assert model.training  # the caller's model is left as it was
        report = chip.verify(model, x)
        assert report.relative_error < 1e-4 and model.training
        with torch.no_grad():
            assert torch.allclose(y, model.eval()(x), atol=1e-4)
    finally:
        chip.close()


def test_a_program_exported_in_training_mode_is_refused():
    model = _dropout_model()
    program = torch.export.export(model, (torch.rand(4, 8),))
    with pytest.raises(UnsupportedLayerError, match=r"training mode.*model\.eval\(\)"):
        deploy(program, backend="ideal", cores=1)
