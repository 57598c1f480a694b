import json

import pytest
import torch

from l2l.cli import main
from l2l.eprop.checkpoint import bundle, read_checkpoint
from l2l.eprop.evaluate import evaluate
from l2l.eprop.task import TaskConfig
from l2l.eprop.train import TrainConfig, train
from nmhw.constants import DEVICES_PER_CELL
from nmhw.errors import NmhwError


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A checkpoint after one iteration on 40 ms runs (fast; the behaviour, not the skill, is
    tested)."""
    path = tmp_path_factory.mktemp("eprop")
    state = train(
        TrainConfig(iterations=1, batch=2, task=TaskConfig(steps=40, hann_length=20)),
        path / "run",
    )
    with torch.no_grad():  # learning signals large enough that the update changes the second run
        state["lsg"]["w_out"] *= 100.0
    return bundle(state, path / "bundle.pt")


def test_ideal_chip_reproduces_software(checkpoint):
    soft = evaluate("software", checkpoint=checkpoint, trajectories=3)
    chip = evaluate("ideal", checkpoint=checkpoint, trajectories=3)
    assert (soft.omega_after - soft.omega_before).abs().max() > 1e-3  # the update matters
    torch.testing.assert_close(chip.omega_before, soft.omega_before, atol=1e-4, rtol=0)
    torch.testing.assert_close(chip.omega_after, soft.omega_after, atol=1e-4, rtol=0)
    torch.testing.assert_close(chip.rmse_velocity(), soft.rmse_velocity(), atol=1e-4, rtol=0)


def test_only_changed_cells_are_reprogrammed(checkpoint):
    result = evaluate("ideal", checkpoint=checkpoint, trajectories=2)
    changed = torch.count_nonzero(result.weights_after != result.weights_before)
    assert result.devices_reprogrammed[0] == DEVICES_PER_CELL * changed
    assert 0 < changed < 255 * 250
    rec = result.weights_after[5:]
    assert torch.count_nonzero(torch.diagonal(rec)) == 0  # no autapses after the update


def test_arms_and_summary(checkpoint):
    result = evaluate("quantized", checkpoint=checkpoint, trajectories=2)
    s = result.summary()
    assert s["backend"] == "quantized" and s["trajectories"] == 2
    assert len(s["rmse_velocity"]) == 2 and s["rmse_position_cm"] >= 0
    assert set(s["rmse_position_cm_by_arm"]) == {"kinematic", "physical"}
    assert s["devices_reprogrammed"] > 0
    assert result.paths_m["physical"].shape == result.tasks.position_m.shape
    # the motion measures are RMS of the commanded and the target velocities
    expected = (result.omega_before[0] ** 2).mean(0).sqrt()
    torch.testing.assert_close(result.omega_rms(before=True)[0], expected)
    assert s["before_update"]["omega_rms"] == pytest.approx(
        result.omega_rms(before=True).mean(0).tolist()
    )
    assert min(s["target_omega_rms"]) > 0


def test_cli_json(checkpoint, capsys):
    assert (
        main(
            [
                "eprop",
                "evaluate",
                "--backend",
                "ideal",
                "--checkpoint",
                str(checkpoint),
                "--trajectories",
                "2",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert {
        "backend",
        "trajectories",
        "rmse_velocity",
        "rmse_position_cm",
        "devices_reprogrammed",
    } <= set(out)
    assert out["backend"] == "ideal" and out["trajectories"] == 2 and len(out["rmse_velocity"]) == 2


def test_backend_spec_carries_options(checkpoint):
    plain = evaluate("pcm", checkpoint=checkpoint, trajectories=1)
    spec = evaluate("pcm:preset=pcmlike", checkpoint=checkpoint, trajectories=1)
    assert spec.backend == "pcm:preset=pcmlike"
    assert not torch.equal(spec.omega_after, plain.omega_after)  # another device model ran
    same = evaluate(
        "pcm", checkpoint=checkpoint, trajectories=1, backend_config={"preset": "pcmlike"}
    )
    torch.testing.assert_close(same.omega_after, spec.omega_after)


@pytest.mark.parametrize(
    "option", [["--drift-s", "60"], ["--no-drift-correct"], ["--backend-option", "seed=3"]]
)
def test_chip_options_without_a_chip_are_refused(checkpoint, option, capsys):
    args = ["eprop", "evaluate", "--backend", "software", "--checkpoint", str(checkpoint)]
    assert main([*args, *option]) == 1
    assert "--backend software runs no chip" in capsys.readouterr().err


def test_unknown_backend_is_a_clear_error(checkpoint):
    with pytest.raises(NmhwError, match="nope"):
        evaluate("nope", checkpoint=checkpoint, trajectories=1)


def test_report_writes_page_and_figures(checkpoint, tmp_path):
    from l2l.eprop.report import write_report

    bench = tmp_path / "bench.txt"
    bench.write_text("batch  fast s/it\n   16  0.50\n")
    page = write_report(
        tmp_path / "docs" / "results-eprop.md",
        checkpoint=checkpoint,
        backends=["ideal"],
        trajectories=2,
        benchmark=bench,
    )
    text = page.read_text()
    assert "| ideal, after the update |" in text and "study: PCM hardware" in text
    assert "0.50" in text and "onehot" in text and "\n- software: base " in text
    for name in (
        "eprop_velocities.png",
        "eprop_trajectories.png",
        "eprop_weights.png",
        "eprop_training.png",
    ):
        assert (tmp_path / "docs" / "figures" / name).stat().st_size > 1000


def test_goal_is_judged_figure_by_figure_on_the_means_the_table_prints(checkpoint, monkeypatch):
    from l2l.eprop import tables

    result = evaluate("software", checkpoint=checkpoint, trajectories=2)
    base, shoulder = (round(float(m), 4) for m in result.rmse_velocity().mean(0))
    cm = round(float(result.rmse_position_cm().mean()), 2)

    def line(label: str) -> str:
        (found,) = [r for r in tables.goal_lines({label: result}) if r.startswith(f"- {label}")]
        return found

    # a goal equal to the printed mean is met; one place lower is not
    monkeypatch.setitem(tables.GOAL, "software", (base, shoulder - 1e-4, cm))
    assert f"base {base:.4f} ≤ {base:.4f}" in line("software")
    assert f"shoulder {shoulder:.4f} > {shoulder - 1e-4:.4f}" in line("software")
    assert line("software").endswith("**not met**")
    monkeypatch.setitem(tables.GOAL, "software", (base, shoulder, cm))
    assert line("software").endswith("**met**")
    # a backend given with options is judged by its name; one without a goal is not
    monkeypatch.setitem(tables.GOAL, "pcm", (base, shoulder, cm - 0.01))
    assert f"end effector {cm:.2f} > {cm - 0.01:.2f} cm" in line("pcm:nu_state_x=0.5")
    assert tables.goal_lines({"ideal": result}) == []


def test_report_evaluates_the_authors_weights_on_their_own_count_and_quotes_their_code(
    checkpoint, tmp_path
):
    from l2l.eprop.report import write_report

    compare = tmp_path / "compare.txt"
    compare.write_text("our code,   their targets: 0.0472 / 0.0425\n")
    page = write_report(
        tmp_path / "results-eprop.md",
        checkpoint=checkpoint,
        backends=[],
        trajectories=2,
        authors=checkpoint,
        authors_trajectories=3,
        authors_code=compare,
    )
    text = page.read_text()
    assert "## The study-schedule run" not in text  # only when asked for
    section = text[text.index("## The authors' released weights") :]
    assert "on 3 held-out targets (seed 1234)" in section
    assert "| software, after the update |" in section
    assert "## Their code and ours on the same targets" in section and "0.0425" in section


def test_report_states_how_far_the_study_run_is(checkpoint, tmp_path):
    from l2l.eprop.report import write_report

    page = write_report(
        tmp_path / "results-eprop.md",
        checkpoint=checkpoint,
        backends=["ideal"],
        trajectories=2,
        study=checkpoint,
    )
    text = page.read_text()
    section = text[text.index("## The study-schedule run") :]
    iterations = read_checkpoint(checkpoint)["iteration"]
    assert f"**{iterations:,} of the study's 100,000 iterations**" in section
    assert "| ideal, after the update |" in section


def test_a_real_arm_driver_plugs_in(checkpoint):
    from l2l.robot import Robot

    class Recorder(Robot):
        name = "recorder"

        def __init__(self):
            self.sent = []

        def follow(self, commands):
            self.sent.append(commands)
            return commands

    arm = Recorder()
    result = evaluate("software", checkpoint=checkpoint, trajectories=2, arms={"real": arm})
    assert set(result.paths_m) == {"real"} and len(arm.sent) == 2  # before and after the update
    assert result.summary()["rmse_position_cm"] == pytest.approx(
        float(result.rmse_position_cm("real").mean())
    )


def test_age_0_is_todays_evaluation_exactly_and_a_year_changes_pcm(checkpoint):
    """``drift_s=0`` (correction asked for or not) runs exactly today's evaluation; a year of
    drift changes what the pcm chip commands, with or without the correction."""
    today = evaluate("pcm", checkpoint=checkpoint, trajectories=2)
    for correct in (True, False):
        fresh = evaluate(
            "pcm", checkpoint=checkpoint, trajectories=2, drift_s=0, drift_correct=correct
        )
        assert torch.equal(fresh.omega_before, today.omega_before)
        assert torch.equal(fresh.omega_after, today.omega_after)
        assert fresh.summary()["age"] == {
            "drift_s": 0.0,
            "drift_corrected": False,
            "chip_time_s": 0.0,
            "backend_drifts": True,
        }
    year = 365 * 86400.0
    for correct in (True, False):
        aged = evaluate(
            "pcm", checkpoint=checkpoint, trajectories=2, drift_s=year, drift_correct=correct
        )
        assert not torch.equal(aged.omega_before, today.omega_before)
        assert aged.summary()["age"]["drift_corrected"] is correct
        assert aged.summary()["age"]["chip_time_s"] == year


def test_age_changes_nothing_on_a_backend_without_drift(checkpoint, capsys):
    fresh = evaluate("ideal", checkpoint=checkpoint, trajectories=2)
    assert (
        main(
            [
                "eprop",
                "evaluate",
                "--backend",
                "ideal",
                "--checkpoint",
                str(checkpoint),
                "--trajectories",
                "2",
                "--drift-s",
                "86400",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["age"] == {
        "drift_s": 86400.0,
        "drift_corrected": False,
        "chip_time_s": 86400.0,
        "backend_drifts": False,
    }
    assert out["rmse_velocity"] == fresh.summary()["rmse_velocity"]


def test_first_run_in_software_is_the_chips_on_ideal(checkpoint):
    chip = evaluate("ideal", checkpoint=checkpoint, trajectories=2)
    soft = evaluate("ideal", checkpoint=checkpoint, trajectories=2, first_run="software")
    torch.testing.assert_close(soft.omega_after, chip.omega_after, atol=1e-4, rtol=0)
    assert soft.summary()["first_run"] == "software"
    with pytest.raises(ValueError, match="first_run"):
        evaluate("ideal", checkpoint=checkpoint, trajectories=1, first_run="host")
