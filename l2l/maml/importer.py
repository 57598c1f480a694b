"""``l2l maml import``: the study authors' released MAML weights as one of our checkpoints.

Their file (``shared/authors-checkpoints/omniglot-maml.pickle``, read by the allow-list
unpickler :func:`l2l.authors.read_authors_weights`) holds ``kernel1``–``kernel4`` in
TensorFlow's HWIO layout (3, 3, in, out) and ``kernel5`` (features, classes). Their conv is
their own im2col: output (i, j) takes rows 2i − 1 + kh and columns 2j − 1 + kw of the input
(zero padding 1, stride 2) in (kh, kw, c) order, against the kernel reshaped to (9 · in, out)
in the same order. That is a plain cross-correlation with PyTorch's stride 2 and padding 1,
so ``weight[o, c, kh, kw] = kernel[kh, kw, c, o]`` (no flip); the head's weight is
``kernel5ᵀ``. What else their network computes travels as config fields: no conv bias, Keras'
batch-norm ε, images resized as ``tf.image.resize`` does, and where the weights came from.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import nn

from l2l.authors import read_authors_weights
from l2l.maml.train import CHECKPOINT_FORMAT, TrainConfig
from l2l.models import OMNIGLOT_CHANNELS, NetworkConfig, OmniglotCNN
from l2l.provenance import ImportedWeights
from l2l.training import command_history
from nmhw.errors import StateError

AUTHORS_PATH = "few_shot_image_classification/checkpoints/pretrained-weights.pickle"
"""The file's path in the authors' repository."""
AUTHORS_NETWORK = NetworkConfig(conv_bias=False, batch_norm_eps=1e-3)
"""Their convs have no bias; their ``BatchNormalization(center=False, scale=False)`` keeps
Keras' ε 1e-3 (and, like ours, normalises with the current batch's statistics)."""
AUTHORS_TRAINING: dict[str, Any] = {"meta_batch": 32, "iterations": 30_000, "seed": 1234}
"""What their README's training command sets (``python main.py --seed 1234 --batch_size=32
--hidden_channels=56 --noise=False``); the rest of :class:`TrainConfig`'s defaults are theirs too
(4 inner steps at α = 0.1, Adam β = 0.001, 5-way 5-shot, 5 queries, head-only inner loop)."""
KERNELS = ("kernel1", "kernel2", "kernel3", "kernel4")
HEAD = "kernel5"


def _expect(weights: dict[str, np.ndarray], name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    w = weights.get(name)
    if (
        w is None
        or w.ndim != len(shape)
        or any(s not in (None, n) for s, n in zip(shape, w.shape, strict=True))
    ):
        found = "absent" if w is None else f"{tuple(w.shape)}"
        wanted = tuple("any" if s is None else s for s in shape)
        raise StateError(
            f"not the authors' Omniglot MAML weights: {name} is {found}, wanted {wanted}"
        )
    return w


def authors_model(weights: dict[str, np.ndarray]) -> OmniglotCNN:
    """Our network, with :data:`AUTHORS_NETWORK`, holding their arrays."""
    extra = sorted(set(weights) - {*KERNELS, HEAD})
    if extra:
        raise StateError(f"not the authors' Omniglot MAML weights: unexpected {', '.join(extra)}")
    c = OMNIGLOT_CHANNELS
    head = _expect(weights, HEAD, (c, None))
    model = OmniglotCNN.from_config(AUTHORS_NETWORK, ways=head.shape[1])
    convs = [m for m in model.features if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        for i, (name, conv) in enumerate(zip(KERNELS, convs, strict=True)):
            kernel = _expect(weights, name, (3, 3, 1 if i == 0 else c, c))
            conv.weight.copy_(torch.from_numpy(kernel).permute(3, 2, 0, 1))  # HWIO → OIHW
        model.head.weight.copy_(torch.from_numpy(head).T)
    return model


def import_authors_maml(path: str | os.PathLike[str], command: str = "") -> dict[str, Any]:
    """A MAML checkpoint (``l2l.maml/1``) of the authors' weights in ``path``: evaluable like
    ours, with no training done here (iteration 0, no optimiser state)."""
    model = authors_model(read_authors_weights(path))
    config = TrainConfig(
        **AUTHORS_TRAINING,
        ways=model.head.out_features,
        resize="tf-bilinear",
        network=AUTHORS_NETWORK,
        imported_from=ImportedWeights.of(path, AUTHORS_PATH),
    )
    empty = torch.zeros(0, 3, dtype=torch.float64)
    return {
        "format": CHECKPOINT_FORMAT,
        "config": config.model_dump(),
        "commands": command_history([], 0, command),
        "iteration": 0,
        "elapsed_s": 0.0,
        "world_size": 1,
        "model": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "history": empty,
        "validation": empty.clone(),
        "initialized_from": None,
    }
