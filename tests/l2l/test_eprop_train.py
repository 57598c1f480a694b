import pytest
import torch

from l2l.cli import main
from l2l.eprop.checkpoint import BUNDLED, bundle, describe, networks_from, read_checkpoint
from l2l.eprop.evaluate import evaluate
from l2l.eprop.figures import _training
from l2l.eprop.task import TaskConfig
from l2l.eprop.train import BEST, VALIDATION_SEED, TrainConfig, train
from nmhw.errors import StateError

SHORT = TaskConfig(steps=30, hann_length=20)
"""Full-size networks on 30 ms runs keep these tests fast."""


def _params(state):
    trainee, lsg = networks_from(state)
    return torch.cat([p.detach().flatten() for p in [*trainee.parameters(), *lsg.parameters()]])


def test_resumed_run_continues_exactly(tmp_path):
    config = TrainConfig(iterations=3, batch=2, checkpoint_every_s=1e9, task=SHORT)
    straight = train(config, tmp_path / "a")
    train(config.model_copy(update={"iterations": 2}), tmp_path / "b")
    resumed = train(config, tmp_path / "b")
    assert resumed["iteration"] == straight["iteration"] == 3
    assert torch.equal(_params(resumed), _params(straight))
    assert resumed["history"]["iteration"] == [2.0, 3.0]  # each run records its last iterations
    assert set(resumed["history"]) >= {"loss", "rmse_base", "rmse_shoulder", "rmse_cm"}


def test_validation_scores_fixed_targets_as_evaluate_does(tmp_path):
    config = TrainConfig(iterations=3, batch=2, val_every=2, val_trajectories=3, task=SHORT)
    state = train(config, tmp_path)
    history = state["history"]
    assert history["val_iteration"] == [2.0, 3.0]  # and at the end
    assert history["val_rmse_base"][0] != history["val_rmse_base"][1]  # the networks learnt
    summary = evaluate(
        "software", checkpoint=tmp_path / "checkpoint.pt", trajectories=3, seed=VALIDATION_SEED
    ).summary()
    assert [history["val_rmse_base"][-1], history["val_rmse_shoulder"][-1]] == pytest.approx(
        summary["rmse_velocity"], rel=1e-6
    )
    assert history["val_rmse_cm"][-1] == pytest.approx(summary["rmse_position_cm"], rel=1e-6)
    assert describe(state)["last_validation"]["rmse_cm"] == history["val_rmse_cm"][-1]
    no_validation = train(config.model_copy(update={"val_every": 0}), tmp_path / "none")
    assert not any(k.startswith("val_") for k in no_validation["history"])
    assert history["val_average_iteration"] == history["val_iteration"]
    assert history["val_average_loss"][-1] != history["val_loss"][-1]  # the mean of 3 iterates
    candidates = [
        (history[f"{prefix}loss"][i], history["val_iteration"][i], weights)
        for prefix, weights in (("val_", "iterate"), ("val_average_", "average"))
        for i in range(2)
    ]
    loss, iteration, weights = min(candidates)  # either weights, whichever validates better
    assert state["best_validation"] == {"iteration": iteration, "loss": loss, "weights": weights}
    best = read_checkpoint(tmp_path / BEST)
    assert best["iteration"] == iteration and best["average"] is None
    assert not (tmp_path / "none" / BEST).exists()
    for run in (history, no_validation["history"]):  # the training figure draws either
        _training(run, tmp_path / "training.png")
        assert (tmp_path / "training.png").stat().st_size > 10_000


def test_training_keeps_no_autapses_and_bundle_is_small_and_continuable(tmp_path):
    state = train(
        TrainConfig(iterations=1, batch=2, task=SHORT),
        tmp_path / "run",
        command="l2l eprop train --iterations 1 --batch 2",
    )
    trainee, lsg = networks_from(state)
    rec = trainee.synapses.weight[:, 5:]
    assert torch.count_nonzero(torch.diagonal(rec)) == 0
    assert torch.count_nonzero(torch.diagonal(lsg.w_rec)) == 0
    path = bundle(state, tmp_path / "bundle.pt")
    assert path.stat().st_size < 5e6
    meta = read_checkpoint(path)
    assert meta["iteration"] == 1 and meta["config"]["seed"] == 0 and meta["wall_time_s"] > 0
    assert meta["command"] == "l2l eprop train --iterations 1 --batch 2"
    cont = train(
        TrainConfig(iterations=2, batch=2, task=SHORT),
        tmp_path / "cont",
        init_from=path,
    )
    assert cont["iteration"] == 2


@pytest.mark.slow
def test_cli_train_writes_checkpoint_and_bundle(tmp_path):
    rc = main(
        [
            "eprop",
            "train",
            "--run-dir",
            str(tmp_path),
            "--iterations",
            "1",
            "--batch",
            "2",
            "--no-progress",
            "--bundle",
            str(tmp_path / "b.pt"),
            "--encoding",
            "binary",
        ]
    )
    assert rc == 0
    assert read_checkpoint(tmp_path / "b.pt")["config"]["task"]["encoding"] == "binary"
    assert (
        main(["eprop", "bundle", "--run-dir", str(tmp_path), "--output", str(tmp_path / "c.pt")])
        == 0
    )
    assert read_checkpoint(tmp_path / "c.pt")["iteration"] == 1
    best = ["eprop", "bundle", "--run-dir", str(tmp_path), "--best", "--output"]
    assert main([*best, str(tmp_path / "d.pt")]) == 0  # validated at the run's last iteration
    assert read_checkpoint(tmp_path / "d.pt")["best_validation"]["iteration"] == 1
    (tmp_path / BEST).unlink()
    assert main([*best, str(tmp_path / "e.pt")]) == 1
    assert not (tmp_path / "e.pt").exists()


def test_foreign_file_is_refused(tmp_path):
    from nmhw.io import save_state

    save_state({"weights": torch.zeros(2)}, tmp_path / "x.pt")
    with pytest.raises(StateError, match="e-prop checkpoint"):
        read_checkpoint(tmp_path / "x.pt")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_train(rank: int, world: int, port: int, run_dir: str) -> None:
    import os

    import torch.distributed as dist

    torch.set_num_threads(1)
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world)
    )
    train(TrainConfig(iterations=1, batch=4, task=SHORT), run_dir)
    dist.barrier()  # no rank tears the group down while another still uses it (gloo aborts)
    dist.destroy_process_group()


@pytest.mark.slow
def test_two_processes_train_like_one(tmp_path):
    """2 gloo ranks × 2 trajectories make (almost) the update of 1 process on 4: gradients are
    averaged exactly except the firing-rate term, which each rank takes on its own share."""
    import torch.multiprocessing as mp

    single = train(TrainConfig(iterations=1, batch=4, task=SHORT), tmp_path / "one")
    mp.start_processes(
        _rank_train,
        args=(2, _free_port(), str(tmp_path / "two")),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    two = read_checkpoint(tmp_path / "two" / "checkpoint.pt")
    assert two["world_size"] == 2 and two["iteration"] == 1
    a, b = _params(single), _params(two)
    assert (a - b).abs().gt(1e-6).float().mean() < 0.02


def _rank_cli(rank: int, world: int, port: int, run_dir: str) -> None:
    import os

    import torch.distributed as dist

    import l2l.eprop.train

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world)
    )
    write = l2l.eprop.train.bundle

    def logged(state, path):
        with open(os.path.join(run_dir, "bundled-by"), "a") as log:
            log.write(f"{rank} {os.path.basename(path)}\n")
        return write(state, path)

    l2l.eprop.train.bundle = logged
    args = ["eprop", "train", "--run-dir", run_dir, "--iterations", "1", "--batch", "4"]
    args += ["--steps", "120", "--threads", "1", "--no-progress"]
    assert main([*args, "--bundle", os.path.join(run_dir, "bundle.pt")]) == 0
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.slow
def test_under_torchrun_only_rank_0_writes_the_bundle(tmp_path):
    """The other ranks neither validate nor average: their state is not the run's."""
    import torch.multiprocessing as mp

    mp.start_processes(
        _rank_cli,
        args=(2, _free_port(), str(tmp_path)),
        nprocs=2,
        join=True,
        start_method="spawn",
    )
    bundles = (tmp_path / "bundled-by").read_text().splitlines()
    assert all(line.startswith("0 ") for line in bundles)  # best.pt too: rank 0 validates
    assert [line for line in bundles if line.endswith("bundle.pt")] == ["0 bundle.pt"]
    assert read_checkpoint(tmp_path / "bundle.pt")["iteration"] == 1


def test_sigterm_stops_after_the_iteration_with_a_checkpoint(tmp_path):
    import os
    import signal
    import threading
    import time

    before = signal.getsignal(signal.SIGTERM)

    def send_once_handled():  # never signal before training installs its handler
        while signal.getsignal(signal.SIGTERM) is before:
            time.sleep(0.01)
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGTERM)

    sender = threading.Thread(target=send_once_handled, daemon=True)
    sender.start()
    config = TrainConfig(iterations=10**6, batch=1, checkpoint_every_s=1e9, task=SHORT)
    state = train(config, tmp_path)
    sender.join(5)
    assert 0 < state["iteration"] < config.iterations
    saved = read_checkpoint(tmp_path / "checkpoint.pt")
    assert saved["iteration"] == state["iteration"]
    assert torch.equal(_params(saved), _params(state))
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is removed afterwards


def test_a_resume_with_other_settings_is_recorded(tmp_path):
    config = TrainConfig(iterations=1, batch=1, task=SHORT)
    first, lower = "l2l eprop train --iterations 1", "l2l eprop train --iterations 3 --lr 1e-4"
    train(config, tmp_path, command=first)
    train(config.model_copy(update={"iterations": 2}), tmp_path, command=first)  # no entry
    state = train(
        config.model_copy(update={"iterations": 3, "lr": 1e-4}),
        tmp_path,
        command=lower,
    )
    assert state["command"] == first
    assert state["commands"] == [
        {"iteration": 0, "command": first},
        {"iteration": 2, "command": lower},
    ]
    path = bundle(state, tmp_path / "b.pt")
    assert read_checkpoint(path)["commands"] == state["commands"]


def test_cli_resume_keeps_the_run_settings(tmp_path):
    args = ["eprop", "train", "--run-dir", str(tmp_path), "--no-progress", "--threads", "1"]
    train(TrainConfig(iterations=1, batch=2, lr=1e-4, task=SHORT), tmp_path)
    assert main([*args, "--iterations", "2"]) == 0  # batch, lr and task settings come from the run
    config = read_checkpoint(tmp_path / "checkpoint.pt")["config"]
    assert config["iterations"] == 2 and config["batch"] == 2 and config["lr"] == 1e-4
    assert config["task"] == SHORT.model_dump()


def test_a_resume_on_another_task_is_refused_but_init_from_may_move(tmp_path, capsys):
    """Before: a logged warning, and the run went on with another code (issue 16's review)."""
    run = tmp_path / "run"
    train(TrainConfig(iterations=1, batch=1, task=SHORT), run)
    args = ["eprop", "train", "--run-dir", str(run), "--no-progress", "--iterations", "2"]
    assert main([*args, "--steps", "40"]) == 1
    err = capsys.readouterr().err
    assert "'steps': (30, 40)" in err and "--init-from" in err
    assert read_checkpoint(run / "checkpoint.pt")["iteration"] == 1  # untouched
    other = SHORT.model_copy(update={"steps": 40})
    state = train(
        TrainConfig(iterations=2, batch=1, task=other),
        tmp_path / "b",
        init_from=run / "checkpoint.pt",
    )
    assert state["config"]["task"]["steps"] == 40


def test_lr_given_on_resume_is_the_rate_from_there_on(tmp_path):
    """--lr on a resume is not decayed again by the iterations already done (issue 16)."""
    run = tmp_path / "run"
    common = [
        "eprop",
        "train",
        "--run-dir",
        str(run),
        "--batch",
        "2",
        "--steps",
        "130",
        "--no-progress",
        "--checkpoint-every-s",
        "1e9",
        "--lr-decay-every",
        "2",
    ]
    assert main([*common, "--iterations", "4"]) == 0
    first = read_checkpoint(run / "checkpoint.pt")
    assert first["config"]["lr_from_iteration"] == 0
    assert first["lr"] == pytest.approx(1.5e-3 * 0.99)  # iteration 3: one decay
    assert main([*common, "--iterations", "6", "--lr", "4e-4"]) == 0
    state = read_checkpoint(run / "checkpoint.pt")
    assert state["config"]["lr_from_iteration"] == 4
    assert state["history"]["lr"][-1] == pytest.approx(4e-4)  # iterations 4 and 5 ran at L
    assert state["lr"] == pytest.approx(4e-4)
    # resumed again without --lr, then with the same --lr: the schedule anchored at 4 holds
    assert main([*common, "--iterations", "7"]) == 0
    assert read_checkpoint(run / "checkpoint.pt")["lr"] == pytest.approx(4e-4 * 0.99)  # iteration 6
    assert main([*common, "--iterations", "8", "--lr", "4e-4"]) == 0
    state = read_checkpoint(run / "checkpoint.pt")
    assert state["config"]["lr_from_iteration"] == 4 and state["lr"] == pytest.approx(4e-4 * 0.99)


def test_lr_schedule_decays_from_its_anchor():
    config = TrainConfig(lr=1e-3, lr_from_iteration=1000, lr_decay=0.5, lr_decay_every=500)
    assert [config.lr_at(i) for i in (1000, 1499, 1500, 2000)] == pytest.approx(
        [1e-3, 1e-3, 5e-4, 2.5e-4]
    )
    assert TrainConfig(lr=1e-3).lr_at(600) == pytest.approx(0.99e-3)


@pytest.mark.parametrize(
    ("contents", "named"),
    [
        ({}, "config: field required; trainee: field required"),
        ({"config": 3, "trainee": {}, "lsg": {}}, "config=3: input should be a valid dictionary"),
        ({"config": {"task": {"steps": "x"}}}, "value error, no batch, seed"),
    ],
)
@pytest.mark.parametrize("command", ["info", "evaluate", "init-from", "bundle"])
def test_a_checkpoint_of_the_right_format_but_wrong_contents_is_one_line(
    tmp_path, capsys, contents, named, command
):
    """Before: AttributeError, KeyError, TypeError deep inside each command."""
    from nmhw.io import save_state

    path = save_state({"format": "l2l.eprop.checkpoint/1", **contents}, tmp_path / "bad.pt")
    args = {
        "info": ["eprop", "info", str(path)],
        "evaluate": ["eprop", "evaluate", "--checkpoint", str(path)],
        "init-from": ["eprop", "train", "--run-dir", str(tmp_path / "run"), "--init-from",
                      str(path), "--no-progress"],
        "bundle": ["eprop", "bundle", "--run-dir", str(tmp_path), "--output", str(tmp_path / "b")],
    }[command]  # fmt: skip
    (tmp_path / "checkpoint.pt").write_bytes(path.read_bytes())  # the run dir `bundle` reads
    capsys.readouterr()
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "a damaged checkpoint (" in err and named in err
    assert len(err.strip().splitlines()) == 1


def test_networks_of_another_shape_are_one_line(tmp_path):
    state = {**read_checkpoint(BUNDLED), "trainee": {"readout": torch.zeros(2)}}
    with pytest.raises(StateError, match="networks are not e-prop's") as raised:
        networks_from(state)
    message = str(raised.value)  # torch's detail, on one line (it kept only its header)
    assert "Missing key(s)" in message and "\n" not in message


def test_a_run_folder_whose_checkpoint_is_a_directory_says_what_to_do(tmp_path, capsys):
    """Before: advice to name the checkpoint checkpoint.pt/chip.pt, which no option can do."""
    (tmp_path / "run" / "checkpoint.pt").mkdir(parents=True)
    assert main(["eprop", "train", "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 1
    assert "checkpoint goes; move it away or give another run folder" in capsys.readouterr().err


def test_train_into_a_run_dir_that_is_a_file_fails_before_any_work(tmp_path, capsys):
    """Before: it trained, then failed writing its first checkpoint (FileExistsError)."""
    (tmp_path / "run").write_text("")
    args = ["eprop", "train", "--run-dir", str(tmp_path / "run"), "--iterations", "100000"]
    assert main([*args, "--no-progress"]) == 1
    assert "is not a writable directory" in capsys.readouterr().err


def test_starting_from_a_checkpoint_past_the_iterations_asked_is_a_clear_error(tmp_path):
    from nmhw.errors import ConfigError

    train(TrainConfig(iterations=1, batch=2, task=SHORT), tmp_path / "a")
    with pytest.raises(ConfigError, match="at iteration 1 already: give --iterations above it"):
        train(
            TrainConfig(iterations=1, batch=2, task=SHORT),
            tmp_path / "b",
            init_from=tmp_path / "a" / "checkpoint.pt",
        )
    assert not (tmp_path / "b" / "checkpoint.pt").exists()
