import pytest
import torch

from l2l.cli import main
from l2l.eprop.averaging import WeightAverage, averaged
from l2l.eprop.checkpoint import describe, networks_from, read_checkpoint
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.task import TaskConfig
from l2l.eprop.train import TrainConfig, train
from nmhw.errors import StateError


def _set(networks, value):
    with torch.no_grad():
        for network in networks:
            for p in network.parameters():
                p.fill_(value)


def _value(average):
    return float(average.networks[1].w_rec.detach()[0, 0])


def test_the_average_is_the_mean_until_its_horizon_then_exponential():
    trainee, lsg = Trainee(), LearningSignalGenerator()
    average = WeightAverage(trainee, lsg, decay=0.75)  # a horizon of 4 iterates
    seen = []
    for value in (1.0, 2.0, 3.0, 4.0, 5.0):
        _set((trainee, lsg), value)
        average.update()
        seen.append(_value(average))
    assert seen[:4] == [1.0, 1.5, 2.0, 2.5]  # the mean of the iterates so far
    assert seen[4] == 2.5 + 0.25 * (5.0 - 2.5)  # then 1 - decay for each new one
    assert average.iterations == 5
    assert float(trainee.readout.detach()[0, 0]) == 5.0  # the networks themselves are left alone


@pytest.mark.parametrize("relative_bf16", [False, True])
def test_a_saved_average_is_restored(relative_bf16):
    g = torch.Generator().manual_seed(0)
    trainee, lsg = Trainee(g), LearningSignalGenerator(g)
    average = WeightAverage(trainee, lsg, decay=0.99)
    average.update()
    with torch.no_grad():
        for p in [*trainee.parameters(), *lsg.parameters()]:
            p.mul_(1.05)  # a step of 5 % of the weights
    average.update()
    saved = average.state_dict(relative_bf16=relative_bf16)
    restored = WeightAverage(trainee, lsg, decay=0.99, saved=saved)
    assert restored.iterations == 2
    for a, b in zip(average.networks, restored.networks, strict=True):
        for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
            if relative_bf16:  # bf16 rounds the 2.5 % offset: ~0.4 % of it, 1e-4 of the weight
                assert (x - y).abs().max() <= 2e-4 * x.abs().max(), name
            else:
                assert torch.equal(x, y), name


SHORT = TaskConfig(steps=30, hann_length=20)


def test_a_resumed_run_keeps_its_average_exactly(tmp_path):
    config = TrainConfig(iterations=3, batch=2, val_every=0, checkpoint_every_s=1e9, task=SHORT)
    straight = train(config, tmp_path / "a")
    train(config.model_copy(update={"iterations": 2}), tmp_path / "b")
    resumed = train(config, tmp_path / "b")
    assert resumed["average"]["iterations"] == straight["average"]["iterations"] == 3
    for part in ("trainee", "lsg"):
        for k, v in straight["average"][part].items():
            assert torch.equal(resumed["average"][part][k], v), k
    assert describe(resumed)["weight_average"] == {"iterations": 3, "decay": 0.9995}
    none = train(config.model_copy(update={"weight_average_decay": 0.0}), tmp_path / "c")
    assert none["average"] is None


def _flat(networks):
    return torch.cat([p.detach().flatten() for n in networks for p in n.parameters()])


def test_bundle_average_ships_the_averaged_weights(tmp_path):
    run = ["eprop", "train", "--run-dir", str(tmp_path), "--batch", "1", "--no-progress"]
    assert main([*run, "--iterations", "2", "--val-every", "0"]) == 0
    state = read_checkpoint(tmp_path / "checkpoint.pt")
    out = tmp_path / "avg.pt"
    bundle = ["eprop", "bundle", "--run-dir", str(tmp_path), "--average", "--output", str(out)]
    assert main(bundle) == 0
    shipped = _flat(networks_from(read_checkpoint(out)))
    assert torch.equal(shipped, _flat(networks_from(averaged(state, "checkpoint"))))
    assert not torch.equal(shipped, _flat(networks_from(state)))  # the mean of 2, not the last
    with pytest.raises(StateError, match="no weight average"):
        averaged({**state, "average": None}, "checkpoint")
