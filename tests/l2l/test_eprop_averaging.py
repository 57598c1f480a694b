import json

import pytest
import torch

from l2l.cli import main
from l2l.eprop.averaging import WeightAverage, averaged
from l2l.eprop.checkpoint import describe, networks_from, read_checkpoint, stored
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.task import TaskConfig
from l2l.eprop.train import TrainConfig, train
from nmhw.errors import StateError
from nmhw.io import save_state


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
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["weights"] == read_checkpoint(out)["weights"] == "average"
    with pytest.raises(StateError, match="no weight average"):
        averaged({**state, "average": None}, "checkpoint")


def test_best_pt_holds_the_weights_that_validated_better(tmp_path):
    config = TrainConfig(iterations=3, batch=2, val_every=3, val_trajectories=3, task=SHORT)
    state = train(config, tmp_path)
    history = state["history"]
    better = "average" if history["val_average_loss"][0] < history["val_loss"][0] else "iterate"
    best = read_checkpoint(tmp_path / "best.pt")
    assert best["weights"] == state["best_validation"]["weights"] == better
    expected = averaged(state, "run") if better == "average" else state
    assert torch.equal(_flat(networks_from(best)), _flat(networks_from(expected)))
    facts = describe(state)
    assert facts["last_validation"] == {
        k: history[f"val_{k}"][-1]
        for k in ("iteration", "loss", "rmse_base", "rmse_shoulder", "rmse_cm")
    }
    assert facts["last_validation_average"]["loss"] == history["val_average_loss"][-1]


def test_a_damaged_average_is_one_line(tmp_path):
    config = TrainConfig(iterations=1, batch=1, val_every=0, task=SHORT)
    state = train(config, tmp_path)
    damaged = {**state, "average": {**state["average"], "iterations": -1}}
    save_state(stored(damaged), tmp_path / "damaged.pt")
    with pytest.raises(StateError, match="damaged checkpoint.*average"):
        read_checkpoint(tmp_path / "damaged.pt")
