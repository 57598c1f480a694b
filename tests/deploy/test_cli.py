import io
import json
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from nmhw.cli import deploy as deploy_cli
from nmhw.cli import main

FACTORY = "l2l.models:omniglot_cnn"


@pytest.fixture
def exported(omniglot, tmp_path):
    path = tmp_path / "omniglot.pt2"
    torch.export.save(torch.export.export(omniglot, (torch.rand(16, 1, 28, 28),)), path)
    return path


def deploy_json(capsys, *argv):
    assert main(["deploy", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_exported_omniglot_report(capsys, exported, tmp_path):
    saved = tmp_path / "chip.pt"
    report = deploy_json(
        capsys, str(exported), "--backend", "ideal", "--verify", "--save", str(saved)
    )
    assert report["cores_used"] == 2
    assert report["devices_total"] == 342_720
    assert [
        (layer["name"], layer["rows"], layer["cols"], len(layer["fragments"]))
        for layer in report["layers"]
    ] == [
        ("features.0", 10, 56, 1),
        ("features.3", 505, 56, 2),
        ("features.6", 505, 56, 2),
        ("features.9", 505, 56, 2),
        ("head", 56, 5, 1),
    ]
    for layer in report["layers"][1:4]:
        assert sorted(f["core"] for f in layer["fragments"]) == [0, 1]
    # --batch (default 32) inputs of the archive's shape, run 16 at a time as exported
    assert report["verify"]["relative_error"] < 1e-4 and report["verify"]["batch"] == 32
    assert set(report["verify"]["layers"]) == {layer["name"] for layer in report["layers"]}
    assert saved.is_file() and report["saved"] == str(saved)


def test_state_dict_with_factory_table(capsys, omniglot, tmp_path):
    path = tmp_path / "weights.pt"
    torch.save(omniglot.state_dict(), path)
    argv = [
        "deploy",
        str(path),
        "--model",
        FACTORY,
        "--input-shape",
        "1,28,28",
        "--backend",
        "quantized",
        "--verify",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr()
    out = printed.out
    assert "342,720 devices" in out and "features.3" in out and "verify" in out
    # the bars the CLI draws from the library's progress events, on stderr
    assert "programmed" in printed.err and "85680/85680 cells" in printed.err
    assert "calibrating output gains" in printed.err


def test_progress_bars_draw_each_phase_and_stop_when_the_deployment_fails():
    from rich.console import Console

    from nmhw.cli.display import ProgressBars
    from nmhw.deploy import ProgressEvent

    file = io.StringIO()
    with pytest.raises(RuntimeError), ProgressBars(Console(file=file, width=100)) as bars:
        bars(ProgressEvent("program", 0, 10, "cells"))
        bars(ProgressEvent("program", 4, 10, "cells", "head"))
        bars(ProgressEvent("program", 10, 10, "cells", finished=True))
        bars(ProgressEvent("output_gains", 0, None, "column groups"))
        raise RuntimeError("the link went down")
    lines = file.getvalue().splitlines()
    assert lines[0].startswith("programmed ") and "10/10 cells" in lines[0]
    assert lines[1].startswith("calibrating output gains ") and "0/? column groups" in lines[1]


def test_calibration_file_and_more_cores(capsys, tmp_path):
    data = tmp_path / "inputs.pt"
    torch.save(torch.rand(8, 1, 28, 28), data)
    report = deploy_json(
        capsys, "--model", FACTORY, "--calibration", str(data), "--backend", "ideal", "--cores", "4"
    )
    assert report["cores_available"] == 4 and report["devices_total"] == 342_720


def test_an_empty_save_path_is_refused_before_any_core_is_programmed(capsys):
    with pytest.raises(SystemExit):
        main(["deploy", "--model", FACTORY, "--backend", "ideal", "--save", ""])
    assert "--save: is empty; give the chip a file name" in capsys.readouterr().err


def test_an_empty_calibration_file_is_refused_rather_than_verified_as_perfect(capsys, tmp_path):
    data = tmp_path / "inputs.pt"
    torch.save(torch.rand(0, 1, 28, 28), data)
    error = run_error(capsys, "--model", FACTORY, "--calibration", str(data), "--backend", "ideal")
    assert "holds no inputs (shape (0, 1, 28, 28))" in error


@pytest.mark.parametrize("flag", [(), ("--no-output-calibration",)], ids=["calibrated", "fixed"])
def test_output_gains_are_calibrated_unless_asked_not_to(capsys, tmp_path, flag):
    from nmhw.io import load_state

    saved = tmp_path / "chip.pt"
    report = deploy_json(
        capsys,
        "--model",
        FACTORY,
        "--input-shape",
        "1,28,28",
        "--backend",
        "pcm",
        "--save",
        str(saved),
        *flag,
    )
    gains = torch.cat([core["output_gain"] for core in load_state(saved)["cores"]])
    assert bool((gains == 1).all()) == bool(flag)
    reported = [f["output_gain"] for layer in report["layers"] for f in layer["fragments"]]
    assert len(reported) == 8 and (set(reported) == {1.0}) == bool(flag)


def run_error(capsys, *argv):
    code = main(["deploy", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("nmhw deploy: error: ")
    return err[-1]


@pytest.mark.parametrize(
    "content, match",
    [(b"", "empty"), (b"not a model at all", "corrupt or not a model file")],
)
def test_bad_files(capsys, tmp_path, content, match):
    path = tmp_path / "model.pt"
    path.write_bytes(content)
    save = tmp_path / "chip.pt"
    assert match in run_error(capsys, str(path), "--backend", "ideal", "--save", str(save))
    assert not save.exists()


def test_pickle_needs_the_flag(capsys, tmp_path, omniglot):
    path = tmp_path / "full.pt"
    torch.save(omniglot, path)
    assert "(on the command line: --trust-pickle)" in run_error(
        capsys, str(path), "--backend", "ideal", "--input-shape", "1,28,28"
    )
    assert (
        main(
            [
                "deploy",
                str(path),
                "--trust-pickle",
                "--backend",
                "ideal",
                "--input-shape",
                "1,28,28",
                "--json",
            ]
        )
        == 0
    )


def test_unsupported_layer_too_large_and_nan(capsys, tmp_path):
    conv3d = tmp_path / "conv3d.pt"
    torch.save(nn.Sequential(nn.Conv3d(1, 2, 3)), conv3d)
    assert "Conv3d" in run_error(
        capsys, str(conv3d), "--trust-pickle", "--backend", "ideal", "--input-shape", "1,5,5,5"
    )
    big = tmp_path / "big.pt"
    torch.save(nn.Sequential(nn.Linear(1000, 600)), big)
    save = tmp_path / "chip.pt"
    assert "needs 12 cores: deploy with cores=12 (on the command line: --cores 12)" in run_error(
        capsys, str(big), "--trust-pickle", "--backend", "ideal", "--save", str(save)
    )
    assert not save.exists()
    small = "ideal:rows=32,cols=32"  # 1000 × 600 onto 32 × 32 cores: 32 × 19 of them
    assert "needs 608 cores: deploy with cores=608 (more than the command line's --cores" in (
        run_error(capsys, str(big), "--trust-pickle", "--backend", small)
    )
    nan = tmp_path / "nan.pt"
    model = nn.Sequential(nn.Linear(4, 3))
    with torch.no_grad():
        model[0].weight[1, 1] = float("nan")
    torch.save(model, nan)
    assert "NaN" in run_error(capsys, str(nan), "--trust-pickle", "--backend", "ideal")


def test_bad_options(capsys, tmp_path):
    assert "(on the command line: --model package.module:factory)" in run_error(
        capsys, "--backend", "ideal"
    )
    weights = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(2)}, weights)
    assert "(on the command line: --model package.module:factory)" in run_error(
        capsys, str(weights), "--backend", "ideal"
    )
    assert "--input-shape" in run_error(capsys, "--model", FACTORY, "--backend", "ideal")
    assert "no backend named 'nope'" in run_error(
        capsys, "--model", FACTORY, "--input-shape", "1,28,28", "--backend", "nope"
    )
    assert "KEY=VALUE" in run_error(
        capsys,
        "--model",
        FACTORY,
        "--input-shape",
        "1,28,28",
        "--backend",
        "ideal",
        "--backend-option",
        "x",
    )
    spec = ["--model", FACTORY, "--input-shape", "1,28,28", "--backend", "ideal:g_max_uS=1"]
    assert main(["deploy", *spec]) == 1  # a backend spec's options reach the config and are checked
    assert "invalid configuration for backend 'ideal'" in capsys.readouterr().err
    assert "calibration batch" in run_error(
        capsys, "--model", FACTORY, "--input-shape", "3,28,28", "--backend", "ideal"
    )


@pytest.mark.parametrize("dynamic", [False, True], ids=["static batch", "dynamic batch"])
def test_an_export_archive_verifies_on_batch_inputs_of_its_input_shape(
    capsys, omniglot, tmp_path, dynamic
):
    path = tmp_path / "omniglot.pt2"
    shapes = {"x": {0: torch.export.Dim("batch", min=2)}} if dynamic else None
    torch.export.save(
        torch.export.export(omniglot, (torch.rand(4, 1, 28, 28),), dynamic_shapes=shapes), path
    )
    report = deploy_json(capsys, str(path), "--backend", "ideal", "--verify", "--batch", "10")
    # a static archive runs 4 at a time: 10 inputs become 12
    assert report["verify"]["batch"] == (10 if dynamic else 12)
    assert report["verify"]["relative_error"] < 1e-4


def test_batch_help_says_what_verification_uses(capsys):
    with pytest.raises(SystemExit):
        main(["deploy", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "export archive's input shape" in text and "again for --verify" in text


@pytest.mark.parametrize("where", ["directory", "under-a-file"])
def test_save_to_an_unwritable_path_is_refused_before_programming(
    where, capsys, exported, tmp_path, monkeypatch
):
    """Before: a traceback, after every core had been programmed."""
    (tmp_path / "file").write_text("")
    target = tmp_path if where == "directory" else tmp_path / "file" / "chip.pt"
    monkeypatch.setattr(deploy_cli, "deploy", lambda *a, **k: pytest.fail("cores were programmed"))
    with pytest.raises(SystemExit) as exit_:  # the option's usage error
        main(["deploy", str(exported), "--backend", "ideal", "--save", str(target)])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_.value.code == 2 and last.startswith("nmhw deploy: error: argument --save: ")
    assert str(target) in last


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_a_save_path_the_file_system_refuses_is_one_line_before_deploying(
    capsys, exported, monkeypatch
):
    """Before: ``/proc/x/y`` passed the permission check as root (``os.access``) and failed only
    when written, after every core had been programmed."""
    monkeypatch.setattr(deploy_cli, "deploy", lambda *a, **k: pytest.fail("cores were programmed"))
    with pytest.raises(SystemExit) as exit_:
        main(["deploy", str(exported), "--backend", "ideal", "--save", "/proc/x/y"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert exit_.value.code == 2
    assert last.startswith("nmhw deploy: error: argument --save: cannot write /proc/x/y: /proc")


def test_a_drawn_batch_too_large_for_memory_is_refused_before_drawing(capsys, exported):
    argv = ["deploy", str(exported), "--backend", "ideal", "--batch", "1000000"]
    assert main([*argv, "--input-shape", "1,28,28"]) == 1
    assert "784,000,000 values, over 268,435,456" in capsys.readouterr().err


DROPOUT_FACTORY = """
import torch
from torch import nn


def build():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Dropout(0.5), nn.Linear(16, 4))
"""


def test_a_factory_in_the_working_directory_is_found_and_deployed_in_eval_mode(
    capsys, tmp_path, monkeypatch
):
    """Before: `--model mymodels:build` was not found from the working directory (the installed
    script's sys.path lacks it), and a factory's model was deployed with Dropout active."""
    (tmp_path / "mymodels_wd.py").write_text(DROPOUT_FACTORY)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    report = deploy_json(
        capsys,
        "--model",
        "mymodels_wd:build",
        "--input-shape",
        "8",
        "--backend",
        "ideal",
        "--verify",
    )
    assert report["verify"]["relative_error"] < 1e-4
    assert str(tmp_path) not in sys.path


def test_a_factory_that_is_nowhere_says_where_it_was_looked_for(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["deploy", "--model", "nonesuch_mod:build", "--backend", "ideal"]) == 1
    assert str(tmp_path) in capsys.readouterr().err
