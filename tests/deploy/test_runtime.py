"""The runtime keeps every tensor on its input's device (checked on ``meta``: no GPU in CI)."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_leaves

from nmhw.deploy import deploy


class MixedDevices(TorchFunctionMode):
    """Records every torch call that mixes tensors (other than 0-d ones) on different devices."""

    def __init__(self) -> None:
        super().__init__()
        self.mixed: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        leaves = tree_leaves((args, kwargs))
        devices = {t.device for t in leaves if isinstance(t, torch.Tensor) and t.dim() > 0}
        if len(devices) > 1:
            self.mixed.append(f"{getattr(func, '__name__', func)} on {sorted(map(str, devices))}")
        return func(*args, **kwargs)


@pytest.mark.parametrize("mode", ["hardware", "software"])
def test_inputs_on_another_device_are_computed_there(mode, monkeypatch):
    # 300 inputs and a bias: two row fragments, the second one holding the bias row.
    chip = deploy(nn.Linear(300, 10), backend="ideal", cores=2)
    chip.parallel = False  # torch-function modes are per thread
    hw = chip.layer("")
    hw.mode = mode
    for core in chip.cores:  # cores that compute on the input's device

        def matvec(x, rows, cols, core=core):
            return x @ core.read(rows=rows, cols=cols).to(x.device)

        monkeypatch.setattr(core, "matvec", matvec)
    x = torch.empty(7, 300, device="meta")
    with MixedDevices() as check:
        y = hw(x)
    assert check.mixed == []
    assert y.device.type == "meta" and y.shape == (7, 10)
