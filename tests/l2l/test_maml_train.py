"""Meta-training: a killed run resumes exactly; 2 processes make the same update as 1."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp

from l2l.maml.train import ForwardWeights, MetaTrainer, TrainConfig
from l2l.models import OmniglotCNN
from l2l.training import Checkpointer, DistributedContext
from nmhw.errors import ConfigError, StateError


def _images(classes: int = 8) -> torch.Tensor:
    return torch.randint(
        0, 256, (classes, 20, 28, 28), generator=torch.Generator().manual_seed(0)
    ).to(torch.uint8)


def _tiny(**kw) -> TrainConfig:
    return TrainConfig(
        **{"iterations": 4, "meta_batch": 2, "inner_steps": 1, "val_every": 2, "val_tasks": 2, **kw}
    )


class Killed(Exception):
    pass


def _kill_at(iteration: int):
    def hook(trainer: MetaTrainer) -> None:
        if trainer.iteration == iteration:
            raise Killed

    return hook


@pytest.mark.parametrize(("bits", "noise"), [(32, 0.0), (4, 0.0), (32, 0.06)])
def test_killed_run_resumes_exactly(tmp_path, bits, noise):
    config = _tiny(bits=bits, weight_noise=noise, iterations=3)
    full = MetaTrainer(config, _images(), _images(6))
    full.run()

    ckpt = Checkpointer(tmp_path / "checkpoint.pt")
    first = MetaTrainer(config, _images(), _images(6), checkpointer=ckpt)
    with pytest.raises(Killed):  # dies after iteration 2; the last checkpoint is from iteration 1
        first.run(checkpoint_every_s=0.0, on_iteration=_kill_at(2))
    state = ckpt.load()
    assert state["iteration"] == 1
    resumed = MetaTrainer(config, _images(), _images(6), checkpointer=ckpt)
    resumed.load_state_dict(state)
    resumed.run()

    for (name, a), b in zip(
        full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    assert full.history == resumed.history and full.validation == resumed.validation
    assert ckpt.load()["iteration"] == 3


def test_sigterm_stops_after_the_step_with_a_checkpoint(tmp_path):
    import os
    import signal

    def terminate_at_2(trainer: MetaTrainer) -> None:
        if trainer.iteration == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # handled: the run finishes this step and saves

    before = signal.getsignal(signal.SIGTERM)
    ckpt = Checkpointer(tmp_path / "checkpoint.pt")
    trainer = MetaTrainer(_tiny(iterations=10), _images(), checkpointer=ckpt)
    trainer.run(checkpoint_every_s=1e9, on_iteration=terminate_at_2)
    assert trainer.iteration == 2 and ckpt.load()["iteration"] == 2
    assert signal.getsignal(signal.SIGTERM) is before


def test_resume_refuses_other_settings(tmp_path):
    trainer = MetaTrainer(_tiny(iterations=1), _images())
    trainer.run()
    other = MetaTrainer(_tiny(inner_lr=0.5), _images())
    with pytest.raises(ConfigError, match="inner_lr"):
        other.load_state_dict(trainer.state_dict())
    longer = MetaTrainer(_tiny(iterations=10), _images())
    longer.load_state_dict(trainer.state_dict())  # the iteration target may change
    assert longer.iteration == 1


def test_resume_may_step_the_meta_learning_rate():
    trainer = MetaTrainer(_tiny(iterations=1), _images())
    trainer.run()
    same, lower = (
        MetaTrainer(_tiny(iterations=2), _images()),
        MetaTrainer(_tiny(iterations=2, meta_lr=1e-4), _images()),
    )
    for t in (same, lower):
        t.load_state_dict(trainer.state_dict())
        t.run()
    assert [g["lr"] for g in lower.optimizer.param_groups] == [1e-4]
    assert lower.state_dict()["config"]["meta_lr"] == 1e-4
    step = {
        n: (a - b).abs().sum()
        for (n, a), b in zip(same.model.named_parameters(), trainer.model.parameters(), strict=True)
    }
    small = {
        n: (a - b).abs().sum()
        for (n, a), b in zip(
            lower.model.named_parameters(), trainer.model.parameters(), strict=True
        )
    }
    assert all(small[n] < step[n] for n in step)  # Adam's step scales with the rate


def test_weight_noise_scales_with_each_output_channel_and_spares_vectors():
    """σ = noise × the channel's max|w| for conv and (per-task) head weights; biases untouched;
    the gradient passes straight through."""
    model = OmniglotCNN()
    forward = ForwardWeights(model, bits=32, noise=0.1, seed=0, device=torch.device("cpu"))
    conv = torch.ones(56, 56, 3, 3) * torch.linspace(0.5, 2.0, 56).view(56, 1, 1, 1)
    draws = torch.stack([forward("features.3.weight", conv) - conv for _ in range(200)])
    measured = draws.std(dim=(0, 2, 3, 4))
    torch.testing.assert_close(measured, 0.1 * torch.linspace(0.5, 2.0, 56), rtol=0.03, atol=0)
    head = torch.full((3, 5, 56), 2.0, requires_grad=True)  # (tasks, out, in)
    noisy = forward("head.weight", head)
    assert 0.15 < float((noisy - head).detach().std()) < 0.25
    noisy.sum().backward()
    assert torch.equal(head.grad, torch.ones_like(head))
    bias = torch.ones(56)
    assert torch.equal(forward("features.3.bias", bias), bias)


def test_resume_may_add_weight_noise_and_records_it():
    trainer = MetaTrainer(_tiny(iterations=1), _images(), command="l2l maml train")
    trainer.run()
    noisy = MetaTrainer(
        _tiny(iterations=2, weight_noise=0.05),
        _images(),
        command="l2l maml train --weight-noise 0.05",
    )
    noisy.load_state_dict(trainer.state_dict())
    noisy.run()
    state = noisy.state_dict()
    assert state["config"]["weight_noise"] == 0.05 and state["weight_rng"] is not None
    assert state["commands"][-1] == {
        "iteration": 1,
        "command": "l2l maml train --weight-noise 0.05",
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_step(rank: int, world: int, port: int, out: str) -> None:
    import os

    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world)
    )
    from l2l.training import init_distributed

    ctx = init_distributed(torch.device("cpu"))
    trainer = MetaTrainer(_tiny(meta_batch=4, inner_steps=2), _images(), ctx=ctx)
    loss, _ = trainer.step()
    if rank == 0:
        grads = {n: p.grad for n, p in trainer.model.named_parameters()}
        torch.save({"grads": grads, "loss": loss}, out)
    dist.barrier()  # no rank tears the group down while another still uses it (gloo aborts)
    dist.destroy_process_group()


@pytest.mark.slow
def test_two_processes_make_the_same_update_as_one(tmp_path):
    """The all-reduced meta-gradient of 2 gloo ranks (2 tasks each) equals 1 process on all 4
    tasks — so Adam, deterministic given the gradient, makes the same update."""
    single = MetaTrainer(_tiny(meta_batch=4, inner_steps=2), _images(), ctx=DistributedContext())
    loss, _ = single.step()
    out = str(tmp_path / "rank0.pt")
    mp.start_processes(
        _rank_step, args=(2, _free_port(), out), nprocs=2, join=True, start_method="spawn"
    )
    two = torch.load(out, weights_only=True)
    for name, p in single.model.named_parameters():
        # equal up to float32 summation order (tasks are reduced in other groupings)
        scale = p.grad.abs().max()
        assert (p.grad - two["grads"][name]).abs().max() <= 1e-5 * scale, name
    assert abs(two["loss"] - loss) < 1e-6


def test_rescaling_conv_channels_onto_the_grid_keeps_the_function():
    from l2l.models import rescale_conv_channels

    torch.manual_seed(0)
    model = OmniglotCNN().double().eval()
    for norm in (m for m in model.features if isinstance(m, torch.nn.BatchNorm2d)):
        norm.eps = 1e-12  # exact but for ε, which scales with the channel
    x = torch.randn(10, 1, 28, 28, dtype=torch.float64)  # centred: no channel is dead
    before = model(x)
    rescale_conv_channels(model, limit=0.875, quantile=0.95)
    for conv in (m for m in model.features if isinstance(m, torch.nn.Conv2d)):
        q = torch.quantile(conv.weight.abs().flatten(1), 0.95, dim=1)
        torch.testing.assert_close(q, torch.full_like(q, 0.875))
    torch.testing.assert_close(model(x), before, rtol=1e-9, atol=1e-9)


def test_a_fresh_4bit_run_starts_from_a_float_model_and_records_it(tmp_path):
    source = MetaTrainer(_tiny(iterations=2), _images(), command="l2l maml train")
    source.run()
    tuned = MetaTrainer(_tiny(bits=4, iterations=1), _images(), command="l2l maml train --bits 4")
    tuned.initialize_from(source.state_dict(), "float.pt")
    x = torch.randn(6, 1, 28, 28)
    torch.testing.assert_close(tuned.model.eval()(x), source.model.eval()(x), rtol=0.02, atol=0.02)
    assert not torch.equal(tuned.model.features[0].weight, source.model.features[0].weight)
    tuned.run()
    state = tuned.state_dict()
    assert state["iteration"] == 1
    assert state["initialized_from"] == {
        "path": "float.pt",
        "model": "32-bit",
        "iteration": 2,
        "elapsed_s": source.elapsed_s,
        "commands": source.state_dict()["commands"],
    }
    resumed = MetaTrainer(_tiny(bits=4, iterations=2), _images())
    resumed.load_state_dict(state)
    assert resumed.state_dict()["initialized_from"] == state["initialized_from"]
    with pytest.raises(StateError, match="fresh run"):
        resumed.initialize_from(source.state_dict(), "float.pt")


def test_initializing_from_another_network_says_what_differs():
    source = MetaTrainer(_tiny(iterations=0, ways=3), _images())
    with pytest.raises(ConfigError, match="does not match"):
        MetaTrainer(_tiny(iterations=0), _images()).initialize_from(source.state_dict(), "x.pt")
    fresh = MetaTrainer(_tiny(iterations=0), _images())
    with pytest.raises(StateError, match="not a MAML checkpoint .*its format is 'other', not"):
        fresh.initialize_from({"format": "other"}, "x.pt")
    with pytest.raises(StateError, match=r"\(a dict without a 'format' field\)"):  # was "(None)"
        fresh.initialize_from({"a": 1}, "x.pt")
    with pytest.raises(StateError, match=r"\(it holds a list\)"):
        fresh.initialize_from([], "x.pt")


def test_a_checkpoint_of_other_ways_is_refused_before_the_test_tasks_are_drawn(tmp_path):
    from l2l.maml.evaluate import evaluate_checkpoint
    from nmhw.io import save_state

    path = save_state(
        MetaTrainer(_tiny(iterations=0, ways=3), _images()).state_dict(), tmp_path / "c.pt"
    )
    with pytest.raises(ConfigError, match="meta-trained on 3-way tasks.*--ways 5"):
        evaluate_checkpoint(path, data_dir=tmp_path / "no-omniglot-here")
