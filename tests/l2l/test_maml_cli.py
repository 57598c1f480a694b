"""``l2l maml train | evaluate | info | report`` end to end on real Omniglot (tiny sizes)."""

from __future__ import annotations

import json

import pytest
import torch

from l2l.cli import main


@pytest.fixture
def run_dir(omniglot_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("NMHW_DATA_DIR", str(omniglot_dir))
    out = tmp_path / "run"
    args = ["maml", "train", "--out", str(out), "--iterations", "2", "--meta-batch", "2",
            "--val-every", "2", "--val-tasks", "2", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    return out


def test_evaluate_json(run_dir, capsys):
    ckpt = run_dir / "checkpoint.pt"
    capsys.readouterr()
    assert (
        main(
            [
                "maml",
                "evaluate",
                "--backend",
                "ideal",
                "--checkpoint",
                str(ckpt),
                "--tasks",
                "2",
                "--json",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["backend"] == "ideal" and result["tasks"] == 2
    assert len(result["accuracy"]) == 5 and all(0 <= a <= 1 for a in result["accuracy"])
    assert result["devices_per_update"] == 1120


def test_a_4bit_model_from_a_float_one_at_nearest_levels(run_dir, tmp_path, capsys):
    out = tmp_path / "run4"
    train = ["maml", "train", "--bits", "4", "--out", str(out), "--meta-batch", "2",
             "--val-every", "0", "--init-from", str(run_dir / "checkpoint.pt"), "--no-progress",
             "--iterations"]  # fmt: skip
    assert main([*train, "1"]) == 0
    assert main([*train, "2"]) == 0  # the same command again resumes the fine-tuned run
    capsys.readouterr()
    assert main(["maml", "info", str(out / "checkpoint.pt")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["iterations"] == 2 and info["config"]["bits"] == 4
    assert (
        info["initialized_from"]["model"] == "32-bit" and info["initialized_from"]["iteration"] == 2
    )
    evaluate = ["maml", "evaluate", "--checkpoint", str(out / "checkpoint.pt"), "--tasks", "2",
                "--rounding", "nearest", "--json"]  # fmt: skip
    assert main(evaluate) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["bits"] == 4 and result["rounding"] == "nearest"
    assert 0 <= result["devices_per_update"] <= 1120


@pytest.mark.slow
def test_resume_info_report(run_dir, tmp_path, capsys):
    ckpt = run_dir / "checkpoint.pt"
    capsys.readouterr()
    assert (
        main(["maml", "train", "--out", str(run_dir), "--iterations", "3", "--no-progress"]) == 0
    )  # resumes
    assert main(["maml", "info", str(ckpt)]) == 0
    info = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert (
        info["iterations"] == 3 and len(info["commands"]) == 2 and info["config"]["meta_batch"] == 2
    )

    out = tmp_path / "docs" / "results-maml.md"
    args = ["maml", "report", "--out", str(out), "--checkpoints", str(ckpt), "--backends", "ideal",
            "--tasks", "2", "--more-tasks", "3", "--more-backends", "ideal"]  # fmt: skip
    assert main(args) == 0
    text = out.read_text()
    assert (
        "| 32-bit | ideal | 2 |" in text and "| 32-bit | ideal | 3 |" in text and "30,000" in text
    )
    for fig in ("maml_loss.png", "maml_accuracy.png", "maml_head_histograms.png"):
        assert (out.parent / "figures" / fig).stat().st_size > 0


def test_other_settings_on_resume_are_refused(run_dir, capsys):
    assert main(["maml", "train", "--out", str(run_dir), "--inner-lr", "0.5", "--no-progress"]) == 1
    assert "inner_lr" in capsys.readouterr().err


@pytest.mark.parametrize("option", ["--meta-batch", "--val-tasks"])
def test_task_counts_past_what_one_draw_holds_are_refused(option, tmp_path, capsys):
    """Before: an allocation of 3.9 TB failed with torch's RuntimeError."""
    args = ["maml", "train", "--out", str(tmp_path / "run"), "--no-progress"]
    assert main([*args, option, "1000000000"]) == 1
    assert "less than or equal to 10000" in capsys.readouterr().err


def test_a_resume_from_a_missing_checkpoint_does_not_start_afresh(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["maml", "train", "--out", str(out), "--no-progress", "--resume"]
    with pytest.raises(SystemExit):
        main([*args, str(tmp_path / "typo.pt")])
    assert "typo.pt: no such file" in capsys.readouterr().err
    (tmp_path / "a.pt").write_bytes(b"")
    with pytest.raises(SystemExit):
        main([*args, str(tmp_path / "a.pt"), "--init-from", str(tmp_path / "a.pt")])
    assert "not allowed with argument" in capsys.readouterr().err
    assert not (out / "checkpoint.pt").exists()


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    assert main(["maml", "evaluate", "--checkpoint", str(tmp_path / "none.pt")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_report_replot_draws_the_histograms_as_a_readable_grid(tmp_path):
    """From the saved numbers alone: one panel per model and backend, not one long row."""
    import shutil
    from pathlib import Path

    from PIL import Image

    docs = Path(__file__).resolve().parents[2] / "docs"
    shutil.copy(docs / "results-maml.json", tmp_path / "results-maml.json")
    assert main(["maml", "report", "--replot", "--out", str(tmp_path / "results-maml.md")]) == 0
    width, height = Image.open(tmp_path / "figures" / "maml_head_histograms.png").size
    assert width <= 2000 and 0.5 < height / width < 2
    assert (tmp_path / "figures" / "maml_accuracy.png").is_file()


def test_too_few_cores_name_the_parameter_and_its_flag(run_dir, capsys):
    ckpt = run_dir / "checkpoint.pt"
    argv = ["maml", "evaluate", "--checkpoint", str(ckpt), "--tasks", "1", "--cores", "1"]
    capsys.readouterr()
    assert main(argv) == 1
    assert "cores=2 (on the command line: --cores 2)" in capsys.readouterr().err


def test_evaluate_on_an_aged_chip_records_the_age(run_dir, capsys):
    args = ["maml", "evaluate", "--backend", "pcm", "--checkpoint", str(run_dir / "checkpoint.pt"),
            "--tasks", "1", "--drift-s", "3600", "--no-drift-correct", "--json"]  # fmt: skip
    capsys.readouterr()
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["age"] == {"drift_s": 3600.0, "drift_corrected": False, "chip_time_s": 3600.0,
                             "backend_drifts": True}  # fmt: skip
    assert main([*args[:-2], "--drift-s", "-1"]) == 1  # a clear error, not a traceback
    assert "age must be a finite number of seconds" in capsys.readouterr().err


def test_evaluate_checkpoint_takes_a_backend_spec_as_e_prop_does(run_dir):
    """One convention: ``"pcm:preset=pcmlike"`` is ``"pcm"`` with ``{"preset": "pcmlike"}``."""
    from l2l.maml.evaluate import evaluate_checkpoint

    ckpt = run_dir / "checkpoint.pt"
    spec = evaluate_checkpoint(ckpt, backend="pcm:preset=pcmlike", tasks=1)
    same = evaluate_checkpoint(ckpt, backend="pcm", backend_config={"preset": "pcmlike"}, tasks=1)
    plain = evaluate_checkpoint(ckpt, backend="pcm", tasks=1)
    assert spec.label == same.label != plain.label  # the label names the preset
    assert spec.histograms.tolist() == same.histograms.tolist()
    assert spec.per_task.tolist() == same.per_task.tolist()


@pytest.mark.parametrize(
    ("contents", "named"),
    [
        ({}, "config: field required; commands: field required"),
        ({"history": torch.zeros(3), "validation": 5, "iteration": "x"}, "iteration='x'"),
    ],
)
@pytest.mark.parametrize("command", ["info", "evaluate", "resume", "init-from"])
def test_a_checkpoint_of_the_right_format_but_wrong_contents_is_one_line(
    tmp_path, capsys, contents, named, command
):
    """Before: KeyError 'history' / 'config', IndexError, deep inside each command."""
    from nmhw.io import save_state

    path = save_state({"format": "l2l.maml/1", **contents}, tmp_path / "bad.pt")
    train = ["maml", "train", "--out", str(tmp_path / "run"), "--no-progress"]
    args = {
        "info": ["maml", "info", str(path)],
        "evaluate": ["maml", "evaluate", "--checkpoint", str(path)],
        "resume": [*train, "--resume", str(path)],
        "init-from": [*train, "--init-from", str(path)],
    }[command]
    capsys.readouterr()
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"{path}: a damaged checkpoint (" in err and named in err
    assert len(err.strip().splitlines()) == 1


def test_train_into_an_out_that_is_a_file_fails_before_any_work(tmp_path, capsys, monkeypatch):
    """Before: it trained, then failed writing its first checkpoint (FileExistsError)."""
    monkeypatch.setattr("l2l.omniglot.data.load_omniglot", lambda *a, **k: pytest.fail("work"))
    (tmp_path / "out").write_text("")
    assert main(["maml", "train", "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    assert "is not a writable directory" in capsys.readouterr().err


def test_one_task_prints_standard_json_and_no_nan(run_dir, capsys):
    """One task has no 95 % interval: before, ``--json`` printed a bare NaN (not JSON)."""
    argv = ["maml", "evaluate", "--checkpoint", str(run_dir / "checkpoint.pt"), "--tasks", "1"]
    capsys.readouterr()
    assert main([*argv, "--json"]) == 0
    result = json.loads(capsys.readouterr().out, parse_constant=pytest.fail)
    assert result["ci95"] == [None] * 5 and len(result["accuracy"]) == 5
    assert main(argv) == 0
    assert "nan" not in capsys.readouterr().out
