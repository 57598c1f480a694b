"""No source module grows past 400 lines: past that a module holds more than one concept."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT_LINES = 400
SOURCES = ("nmhw", "backends", "l2l", "benchmarks", "examples")


def test_no_source_module_is_over_the_limit():
    modules = [p for package in SOURCES for p in sorted((ROOT / package).rglob("*.py"))]
    assert len(modules) > 50  # the rule sees the tree, not an empty glob
    long = {
        str(p.relative_to(ROOT)): n
        for p in modules
        if (n := len(p.read_text().splitlines())) > LIMIT_LINES
    }
    assert not long, f"split these along their concepts (over {LIMIT_LINES} lines): {long}"
