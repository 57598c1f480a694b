"""The README's main job: bundled models adapting on a backend, as one command."""

from __future__ import annotations

import json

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
