"""``l2l eprop import``: the authors' released weights as a bundle that every command takes."""

import json
import os
import pickle

import pytest
import torch

from l2l.cli import main
from l2l.eprop.checkpoint import networks_from, read_checkpoint
from l2l.eprop.evaluate import evaluate


@pytest.fixture
def robot(authors_checkpoints):
    return authors_checkpoints / "robot-eprop.pickle"


def test_import_maps_the_six_arrays_and_records_semantics_and_source(robot, tmp_path, capsys):
    from l2l.authors import read_authors_weights

    out = tmp_path / "authors.pt"
    assert main(["eprop", "import", str(robot), "--out", str(out)]) == 0
    state = read_checkpoint(out)
    trainee, lsg = networks_from(state)
    w = {k: torch.from_numpy(v) for k, v in read_authors_weights(robot).items()}
    assert torch.equal(trainee.theta()[:5], w["W_in_trainee"])
    assert torch.equal(trainee.synapses.weight.T[5:], w["W_rec_trainee"])
    assert torch.equal(trainee.readout, w["W_out_trainee"])
    assert torch.equal(lsg.w_in, w["W_in_lsg"]) and torch.equal(lsg.w_out, w["W_out_lsg"])
    task = state["config"]["task"]
    assert task["encoding"] == "binary" and task["steps"] == 249
    assert state["config"]["alif_threshold_gradient"] is False
    source = state["config"]["imported_from"]
    assert source["commit"].startswith("cc689bdf") and len(source["sha256"]) == 64
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["imported_from"]["repository"] == "IGITUGraz/RapidLearningInMemoryComputing"
    capsys.readouterr()
    assert main(["eprop", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["imported_from"]["path"].endswith("pretrained-weights.pickle")
    assert info["recipe"]["alif_threshold_gradient"] is False


def test_training_from_imported_weights_keeps_their_source(robot, tmp_path):
    """A run started from the authors' bundle, and its resume, still say where it began."""
    out = tmp_path / "authors.pt"
    assert main(["eprop", "import", str(robot), "--out", str(out)]) == 0
    source = read_checkpoint(out)["config"]["imported_from"]
    run = ["eprop", "train", "--run-dir", str(tmp_path / "run"), "--batch", "1", "--no-progress"]
    assert main([*run, "--iterations", "1", "--init-from", str(out)]) == 0
    assert main([*run, "--iterations", "2"]) == 0  # a resume without --init-from
    state = read_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["iteration"] == 2 and state["config"]["imported_from"] == source


def test_imported_weights_learn_in_one_shot_in_software(robot, tmp_path):
    """Their weights in our code: one update takes the arm from barely moving to the target."""
    out = tmp_path / "authors.pt"
    assert main(["eprop", "import", str(robot), "--out", str(out)]) == 0
    s = evaluate("software", checkpoint=out, trajectories=16, seed=1234).summary()
    before, after = s["before_update"]["rmse_velocity"], s["rmse_velocity"]
    assert all(b > 0.3 for b in before)  # the arm barely moves before the update
    assert all(a < 0.1 for a in after)  # the authors' weights reach ≈ 0.05 rad/s (issue 16)
    assert s["rmse_position_cm"] < 5.0


class _Payload:
    def __reduce__(self):
        return (os.system, ("touch RAN",))


def test_import_refuses_a_pickle_that_would_run_code_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    hostile = tmp_path / "pretrained-weights.pickle"
    hostile.write_bytes(pickle.dumps({"W_in_lsg": _Payload()}))
    assert main(["eprop", "import", str(hostile), "--out", str(tmp_path / "x.pt")]) != 0
    err = capsys.readouterr().err.strip()
    assert "refused" in err and "posix.system" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "RAN").exists() and not (tmp_path / "x.pt").exists()
