"""On-chip evaluation through the deploy API: delta rule = inner SGD step, ideal = software."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

from l2l.maml.algorithm import MAML
from l2l.maml.evaluate import delta_rule, evaluate_on_backend, load_meta_trained
from l2l.maml.train import MetaTrainer, TrainConfig
from l2l.models import OmniglotCNN
from l2l.omniglot.tasks import TaskSampler
from nmhw.errors import StateError


def _tasks(n: int = 3):
    images = torch.randint(0, 256, (10, 20, 28, 28), generator=torch.Generator().manual_seed(1)).to(
        torch.uint8
    )
    return TaskSampler(images, seed=2).sample(n)


def test_delta_rule_is_sgd_on_mean_cross_entropy():
    torch.manual_seed(0)
    w = torch.randn(5, 56, requires_grad=True)
    h, labels = torch.randn(25, 56), torch.randint(0, 5, (25,))
    (g,) = torch.autograd.grad(F.cross_entropy(h @ w.T, labels), w)
    f = torch.softmax(h @ w.T, dim=1).detach()
    assert torch.allclose(
        delta_rule(w.detach(), h, f, labels, 0.1), w.detach() - 0.1 * g, atol=1e-6
    )


def test_ideal_backend_matches_software_maml():
    torch.manual_seed(0)
    model = OmniglotCNN()
    with torch.no_grad():
        model.head.weight.mul_(3)  # a head that does not start at chance
    batch = _tasks()
    software = MAML(model, inner_steps=4, inner_lr=0.4).step_accuracy(batch)
    result = evaluate_on_backend(model, batch, backend="ideal", inner_steps=4, inner_lr=0.4)
    assert torch.allclose(result.per_task, software)
    public = result.public()
    assert (
        public["devices_per_update"]
        == 1120
        == public["devices_per_update_min"]
        == public["devices_per_update_max"]
    )
    assert len(public["accuracy"]) == 5 and all(0 <= a <= 1 for a in public["accuracy"])
    assert torch.allclose(result.histograms.sum(1), torch.ones(5))
    json.dumps(public)


@pytest.mark.parametrize("backend", ["quantized"])
def test_4bit_model_on_a_noisy_backend_programs_only_the_head(backend):
    torch.manual_seed(0)
    result = evaluate_on_backend(OmniglotCNN(), _tasks(2), backend=backend, bits=4, seed=3)
    assert result.per_task.shape == (5, 2)
    assert all(d <= 1120 for d in result.devices_per_update) and max(result.devices_per_update) > 0


def test_nearest_rounding_programs_the_nearest_levels_every_time():
    """``rounding="nearest"``: deterministic, so two evaluations agree exactly, and a head whose
    levels do not move re-programs nothing; stochastic rounding re-draws at every update."""
    from l2l.maml.quantize import nearest_round_4bit

    torch.manual_seed(0)
    model, batch = OmniglotCNN(), _tasks(2)
    runs = [
        evaluate_on_backend(model, batch, backend="ideal", bits=4, rounding="nearest", seed=s)
        for s in (1, 2)
    ]
    assert torch.equal(runs[0].per_task, runs[1].per_task)  # nothing random left
    assert runs[0].public()["rounding"] == "nearest"
    levels = nearest_round_4bit(torch.tensor([-1.2, -0.51, -0.0624, 0.0626, 0.43, 0.93, 2.0]))
    assert levels.tolist() == [-1.0, -0.5, 0.0, 0.125, 0.375, 0.875, 0.875]
    with torch.no_grad():
        model.head.weight.fill_(0.0626)  # just past half a level (1/16); tiny updates keep it there
    kept = evaluate_on_backend(
        model, batch, backend="ideal", bits=4, rounding="nearest", inner_lr=1e-5
    )
    assert max(kept.devices_per_update) == 0
    drawn = evaluate_on_backend(
        model, batch, backend="ideal", bits=4, rounding="stochastic", inner_lr=1e-5
    )
    assert min(drawn.devices_per_update) > 0  # about half the cells flip between 0 and 1/8
    with pytest.raises(ValueError, match="rounding"):
        evaluate_on_backend(model, batch, backend="ideal", bits=4, rounding="up")


def test_checkpoint_round_trip(tmp_path):
    from l2l.training import Checkpointer

    trainer = MetaTrainer(
        TrainConfig(iterations=0, val_every=0),
        torch.zeros(6, 20, 28, 28, dtype=torch.uint8),
        checkpointer=Checkpointer(tmp_path / "c.pt"),
    )
    trainer.run()
    meta = load_meta_trained(tmp_path / "c.pt")
    assert meta.iteration == 0 and meta.config["bits"] == 32
    for a, b in zip(
        meta.model.state_dict().values(), trainer.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    (tmp_path / "bad.pt").write_bytes(b"x")
    with pytest.raises(StateError):
        load_meta_trained(tmp_path / "bad.pt")


def _pcm_run(model, batch, **age):
    return evaluate_on_backend(model, batch, backend="pcm", inner_steps=2, inner_lr=0.4, **age)


def test_age_0_is_todays_evaluation_exactly_and_a_year_changes_pcm():
    """``drift_s=0`` runs exactly today's evaluation (no correction either: nothing drifted);
    after a year the head reads back differently, corrected or not."""
    torch.manual_seed(0)
    model = OmniglotCNN()
    with torch.no_grad():
        model.head.weight.mul_(3)
    batch = _tasks(2)
    today = _pcm_run(model, batch)
    fresh = _pcm_run(model, batch, drift_s=0.0, drift_correct=True)
    assert torch.equal(fresh.per_task, today.per_task)
    assert torch.equal(fresh.histograms, today.histograms)
    assert fresh.public()["age"] == {
        "drift_s": 0.0,
        "drift_corrected": False,
        "chip_time_s": 0.0,
        "backend_drifts": True,
    }
    year = 365 * 86400.0
    aged = _pcm_run(model, batch, drift_s=year, drift_correct=False)
    assert aged.public()["age"]["drift_corrected"] is False
    assert aged.public()["age"]["chip_time_s"] == year
    corrected = _pcm_run(model, batch, drift_s=year)
    assert corrected.public()["age"]["drift_corrected"] is True
    assert not torch.equal(corrected.histograms, today.histograms)


def test_age_changes_nothing_on_ideal():
    torch.manual_seed(0)
    model, batch = OmniglotCNN(), _tasks(2)
    fresh = evaluate_on_backend(model, batch, backend="ideal", inner_steps=2)
    aged = evaluate_on_backend(model, batch, backend="ideal", inner_steps=2, drift_s=86400.0)
    assert torch.equal(aged.per_task, fresh.per_task)
    assert aged.public()["age"]["backend_drifts"] is False
    assert aged.public()["age"]["drift_corrected"] is False


def test_frozen_batch_norm_uses_the_statistics_it_measured():
    """Once frozen, an image's output no longer depends on the batch it comes in."""
    from l2l.maml.evaluate import freeze_batch_norm

    torch.manual_seed(0)
    model, x = OmniglotCNN().eval(), torch.rand(12, 1, 28, 28)
    with torch.no_grad():
        assert not torch.allclose(model(x)[:4], model(x[:4]), atol=1e-4)
        freeze_batch_norm(model, torch.rand(20, 1, 28, 28))
        torch.testing.assert_close(model(x)[:4], model(x[:4]))


def test_ablations_change_nothing_where_nothing_drifts():
    """On ideal the head on a chip of its own reads what the chip's head reads."""
    torch.manual_seed(0)
    model = OmniglotCNN()
    with torch.no_grad():
        model.head.weight.mul_(3)
    batch, calibration = _tasks(2), torch.rand(20, 1, 28, 28)
    options = {"backend": "ideal", "inner_steps": 2, "calibration": calibration}
    fresh = evaluate_on_backend(model, batch, **options)
    aged = evaluate_on_backend(model, batch, **options, head="aged", drift_s=86400.0)
    assert torch.equal(aged.per_task, fresh.per_task) and aged.public()["head"] == "aged"
    with pytest.raises(ValueError, match="calibration"):
        evaluate_on_backend(model, batch, backend="ideal", batch_norm="frozen")
    with pytest.raises(ValueError, match="head must be one of"):
        evaluate_on_backend(model, batch, backend="ideal", head="old")
