"""The device and output-file option types: refused at parse time, before any work."""

import argparse

import pytest
import torch

from l2l.cli import main
from l2l.eprop.checkpoint import BUNDLED
from nmhw.cli.arguments import DEVICE, INPUT_FILE, output_file


def test_a_device_this_machine_lacks_is_refused(monkeypatch):
    assert DEVICE("cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for text, reason in [
        ("cuda", "no usable CUDA GPU"),
        ("cuda:1", "no usable CUDA GPU"),
        ("gpu", "not a torch device"),
        ("meta", "needs cpu, cuda or mps"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=reason):
            DEVICE(text)


def test_a_gpu_past_the_count_or_an_absent_mps_is_refused(monkeypatch):
    """The branches a machine with one GPU, or a Mac without MPS, takes (none here)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert DEVICE("cuda") == "cuda" and DEVICE("cuda:0") == "cuda:0"
    with pytest.raises(argparse.ArgumentTypeError, match="cuda:1: this machine has 1 CUDA"):
        DEVICE("cuda:1")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(argparse.ArgumentTypeError, match="mps: this machine has no usable MPS"):
        DEVICE("mps")
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    assert DEVICE("mps") == "mps"


def test_an_output_file_must_be_a_writable_file_name(tmp_path):
    parse = output_file("the report", "results.md")
    assert parse(str(tmp_path / "new" / "page.md")) == tmp_path / "new" / "page.md"
    (tmp_path / "a-file").write_text("")
    for text, reason in [
        ("", "is empty; give the report a file name"),
        (str(tmp_path), f"give the report a file name, e.g. {tmp_path / 'results.md'}"),
        (str(tmp_path / "a-file" / "page.md"), "not a writable directory"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=reason):
            parse(text)


def test_an_empty_bundle_output_leaves_the_package_bundle_alone(tmp_path, capsys):
    before = BUNDLED.stat().st_mtime_ns
    with pytest.raises(SystemExit) as exit_:
        main(["eprop", "bundle", "--run-dir", str(tmp_path), "--output", ""])
    assert exit_.value.code == 2 and "--output: is empty" in capsys.readouterr().err
    assert BUNDLED.stat().st_mtime_ns == before


def test_a_core_on_a_device_this_machine_lacks_or_with_an_infinite_setting_is_refused(
    monkeypatch,
):
    from nmhw.registry import create_core

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="no usable CUDA GPU"):
        create_core("ideal", device="cuda")
    with pytest.raises(ValueError, match="finite number"):
        create_core("pcm", drift_scale=float("inf"))


@pytest.mark.parametrize("option", [["--workers", "1000000000"], ["--threads", "0"]])
def test_serve_refuses_thread_counts_it_cannot_start(option, capsys):
    from nmhw.cli import main as nmhw_main

    with pytest.raises(SystemExit) as exit_:
        nmhw_main(["serve", "--backend", "ideal", *option])
    assert exit_.value.code == 2 and option[0] in capsys.readouterr().err


def test_an_input_file_must_exist_and_be_a_file(tmp_path):
    (tmp_path / "bench.txt").write_text("batch 90: 1.6 s/it")
    assert INPUT_FILE(str(tmp_path / "bench.txt")) == tmp_path / "bench.txt"
    for text, reason in [
        (str(tmp_path / "none.txt"), "no such file"),
        (str(tmp_path), "a directory"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=reason):
            INPUT_FILE(text)
