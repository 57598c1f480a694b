"""A report's saved numbers (its JSON) that are damaged or of another shape: one line, no work."""

import pytest

from l2l.cli import main
from l2l.reporting import saved_numbers
from nmhw.errors import StateError


def test_saved_numbers_must_be_an_object_of_the_entries(tmp_path):
    path = tmp_path / "page.json"
    path.write_text('{"32-bit": [{"accuracy": [0.2]}]}')
    assert saved_numbers(path, list, "rerun")["32-bit"] == [{"accuracy": [0.2]}]
    for text, reason in [
        ("[1, 2]", "not the saved numbers"),
        ('{"x": 1}', "not the saved"),
        ("{", "cannot read"),
    ]:
        path.write_text(text)
        with pytest.raises(StateError, match=f"{reason}.*; rerun"):
            saved_numbers(path, list, "rerun")


@pytest.mark.parametrize(
    ("command", "saved"),
    [
        (["drift", "report", "--reuse"], '{"runs": 5}'),
        (["drift", "report", "--reuse"], '{"runs": {"a": 1}}'),
        (["maml", "report", "--replot"], '{"x": 1}'),
    ],
)
def test_a_report_refuses_saved_numbers_of_another_shape(command, saved, tmp_path, capsys):
    (tmp_path / "page.json").write_text(saved)
    assert main([*command, "--out", str(tmp_path / "page.md")]) == 1
    err = capsys.readouterr().err
    assert "page.json" in err and "Traceback" not in err
