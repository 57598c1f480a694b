"""``l2l drift report``: every age corrected and not, the ablations, the figure, and resuming."""

from __future__ import annotations

import json

import pytest

from l2l.drift import figure, report, runs
from l2l.maml.evaluate import bundled_checkpoint


@pytest.fixture(scope="module")
def page(omniglot_dir, tmp_path_factory):
    return report.write_report(
        tmp_path_factory.mktemp("drift") / "docs" / "results-drift.md",
        maml_checkpoints=[bundled_checkpoint()],
        backend="ideal",
        ages=["0", "1 day"],
        tasks=2,
        trajectories=2,
        data_dir=omniglot_dir,
    )


@pytest.mark.slow
def test_page_tables_figure_and_runs(page):
    text = page.read_text()
    assert "| 32-bit + noise 0.06 | — | 1 day | yes |" in text
    assert "| 32-bit + noise 0.06 | batch norm frozen | 1 day | no |" in text
    assert "| 32-bit + noise 0.06 | head as old as the body | 0 | — |" in text
    assert "| first run in software | 1 day | yes |" in text
    assert (page.parent / "figures" / figure.FIGURE).stat().st_size > 10_000
    saved = json.loads(page.with_suffix(".json").read_text())["runs"]
    # 3 runs (0; 1 day corrected and not) of MAML as deployed, frozen and aged head, of e-prop as
    # deployed and first run in software; the pcm-only ablations do not run on ideal
    assert len(saved) == 15
    assert all(
        r["age"]["backend_drifts"] is False for r in saved.values()
    )  # ideal: age changes nothing


@pytest.mark.slow
def test_reuse_runs_nothing_again(page, omniglot_dir, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("a finished run was evaluated again")

    before = page.read_text()
    monkeypatch.setattr(runs, "evaluate_run", fail)
    again = report.write_report(
        page,
        maml_checkpoints=[bundled_checkpoint()],
        backend="ideal",
        ages=["0", "1 day"],
        tasks=2,
        trajectories=2,
        data_dir=omniglot_dir,
        reuse=True,
    )
    assert again.read_text() == before


def test_unknown_age_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown ages"):
        report.write_report(tmp_path / "x.md", ages=["2 weeks"])
