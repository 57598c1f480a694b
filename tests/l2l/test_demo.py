"""The README's main job: bundled models adapting on a backend, as one command."""

from __future__ import annotations

import json

import pytest

from l2l.cli import main


def test_demo_json_reports_both_tasks_on_both_runs(omniglot_dir, capsys):
    code = main(
        [
            "demo",
            "--backend",
            "quantized",
            "--tasks",
            "2",
            "--trajectories",
            "1",
            "--data-dir",
            str(omniglot_dir),
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["maml"]) == {"ideal", "quantized"}
    assert set(out["eprop"]) == {"software", "quantized"}
    assert len(out["maml"]["quantized"]["accuracy"]) == 5
    assert out["maml"]["quantized"]["devices_per_update"] == 1120
    assert len(out["eprop"]["quantized"]["rmse_velocity"]) == 2
    assert out["eprop"]["quantized"]["devices_reprogrammed"] > 0


def test_a_bad_eprop_checkpoint_fails_before_the_maml_half(tmp_path, monkeypatch, capsys):
    """Before: the MAML evaluations ran first, then the e-prop file was found wanting."""
    bad = tmp_path / "eprop.pt"
    bad.write_bytes(b"not a checkpoint")
    ran = []
    monkeypatch.setattr("l2l.maml.evaluate.evaluate_checkpoint", lambda *a, **k: ran.append(a))
    assert main(["demo", "--backend", "quantized", "--eprop-checkpoint", str(bad)]) == 1
    assert "eprop.pt" in capsys.readouterr().err and ran == []
    with pytest.raises(SystemExit, match="2"):  # a usage error, as argparse gives
        main(["demo", "--eprop-checkpoint", str(tmp_path / "missing.pt")])
