"""Training runs SIGKILLed for real — between checkpoints and in the middle of writing one —
resume to a final state bitwise equal to an uninterrupted run's (the wall clock and the command
history aside). Each run is a fresh process; the kill is ``SIGKILL``, nothing is flushed."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
import torch

from nmhw.io import load_state

pytestmark = pytest.mark.slow

RUN = """
import sys, time
import torch
torch.set_num_threads(1)
from l2l.training import Checkpointer
from nmhw import io

kind, run_dir = sys.argv[1], sys.argv[2]
kill_after_save, hang_at_save = int(sys.argv[3]), int(sys.argv[4])
saves = 0
original_fsync, original_save = io.os.fsync, Checkpointer.save

def fsync(fd):  # the hang_at_save-th checkpoint write stops between its data and its rename
    if saves + 1 == hang_at_save:
        print("writing", flush=True)
        time.sleep(120)
    original_fsync(fd)

def save(self, state):
    global saves
    original_save(self, state)
    saves += 1
    print("saved", state["iteration"], flush=True)
    if saves == kill_after_save:  # wait for the kill: the next checkpoint must not land first
        time.sleep(120)

io.os.fsync, Checkpointer.save = fsync, save
if kind == "eprop":
    from l2l.eprop.task import TaskConfig
    from l2l.eprop.train import TrainConfig, train
    config = TrainConfig(iterations=14, batch=1, checkpoint_every_s=1e-9,
                         val_every=4, val_trajectories=2,
                         task=TaskConfig(steps=30, hann_length=20))
    train(config, run_dir)
else:
    from l2l.maml.train import MetaTrainer, TrainConfig
    config = TrainConfig(iterations=6, meta_batch=2, inner_steps=1, val_every=2, val_tasks=2)
    images = lambda n: torch.randint(0, 256, (n, 20, 28, 28),
                                     generator=torch.Generator().manual_seed(0)).to(torch.uint8)
    checkpointer = Checkpointer(f"{run_dir}/checkpoint.pt")
    trainer = MetaTrainer(config, images(8), images(6), checkpointer=checkpointer)
    if checkpointer.exists():
        trainer.load_state_dict(checkpointer.load())
    trainer.run(checkpoint_every_s=0.0)
print("done", flush=True)
"""

VARIES = {"wall_time_s", "elapsed_s", "command", "commands"}
"""What a resumed run may record differently: time and provenance, not the trajectory."""


def run(kind: str, run_dir, *, kill_after_save: int = 0, hang_at_save: int = 0) -> None:
    """Run to the end, or SIGKILL the process once its ``kill_after_save``-th checkpoint is
    written (its next iteration's metrics not yet saved) or while it writes its
    ``hang_at_save``-th."""
    proc = subprocess.Popen(
        [sys.executable, "-c", RUN, kind, str(run_dir), str(kill_after_save), str(hang_at_save)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        saves = 0
        for line in proc.stdout:
            saves += line.startswith("saved")
            if (kill_after_save and saves == kill_after_save) or line == "writing\n":
                proc.send_signal(signal.SIGKILL)
                assert proc.wait(timeout=30) == -signal.SIGKILL
                return
            if line == "done\n":
                break
        assert proc.wait(timeout=300) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def assert_bitwise_equal(a, b, where: str = "state") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) - VARIES == set(b) - VARIES, where
        for k in set(a) - VARIES:
            assert_bitwise_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_bitwise_equal(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b, where


@pytest.mark.parametrize("kind", ["eprop", "maml"])
def test_a_sigkilled_run_resumes_bitwise_like_an_uninterrupted_one(kind, tmp_path):
    """Before: e-prop lost the metrics of its history window not yet averaged, so the resumed
    history differed (networks, Adam and RNG were already equal)."""
    run(kind, tmp_path / "straight")
    reference = load_state(tmp_path / "straight" / "checkpoint.pt")
    # e-prop: killed once iteration 12 is saved, its window holding 11-12; MAML: once 3 is.
    killed = {"eprop": 12, "maml": 3}[kind]
    run(kind, tmp_path / "between", kill_after_save=killed)
    assert load_state(tmp_path / "between" / "checkpoint.pt")["iteration"] == killed
    run(kind, tmp_path / "between")
    assert_bitwise_equal(reference, load_state(tmp_path / "between" / "checkpoint.pt"))

    run(kind, tmp_path / "writing", hang_at_save=killed + 1)  # killed writing the next one
    temps = list((tmp_path / "writing").glob(".checkpoint.pt.*.tmp"))
    assert len(temps) == 1
    assert load_state(tmp_path / "writing" / "checkpoint.pt")["iteration"] == killed
    run(kind, tmp_path / "writing")
    assert_bitwise_equal(reference, load_state(tmp_path / "writing" / "checkpoint.pt"))
    assert not list((tmp_path / "writing").glob(".checkpoint.pt.*.tmp"))
