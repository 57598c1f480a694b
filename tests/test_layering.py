"""The import arrows point one way: l2l → nmhw ← backends, the CLI on top (docs/architecture.md).

Command-line modules (``nmhw/cli/``, in l2l a ``cli.py`` or a ``cli/`` package, and the
``__main__.py`` entry points) draw with rich and reuse nmhw's CLI helpers; the library below
them reports through callbacks and returned data, so it imports neither. ``ruff``'s TID251 bans
the same two names at lint time.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "nmhw": {"backends", "l2l"},
    "l2l": {"backends"},
    "examples": {"backends"},
    "backends": {"l2l"},
}
LIBRARIES = ("nmhw", "l2l", "backends")
CLI_ONLY = ("rich", "nmhw.cli")


def imported_modules(path: Path) -> set[str]:
    """Every absolute module an import statement in ``path`` names, function-level ones included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def imported_packages(path: Path) -> set[str]:
    return {name.split(".")[0] for name in imported_modules(path)}


def is_cli_module(path: Path) -> bool:
    """A command-line module: ``nmhw/cli/…``, any ``cli.py`` / ``cli/`` package, ``__main__.py``."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return "cli" in parts or parts[-1] == "__main__"


def library_modules() -> list[Path]:
    return [
        p for lib in LIBRARIES for p in sorted((ROOT / lib).rglob("*.py")) if not is_cli_module(p)
    ]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_import_against_the_arrows(package):
    offending = {
        str(path.relative_to(ROOT)): sorted(imported_packages(path) & FORBIDDEN[package])
        for path in sorted((ROOT / package).rglob("*.py"))
    }
    offending = {k: v for k, v in offending.items() if v}
    assert not offending, f"{package}/ must not import {sorted(FORBIDDEN[package])}: {offending}"


@pytest.mark.parametrize("banned", CLI_ONLY)
def test_only_command_line_modules_import(banned):
    offending = sorted(
        str(path.relative_to(ROOT))
        for path in library_modules()
        if any(m == banned or m.startswith(banned + ".") for m in imported_modules(path))
    )
    assert not offending, f"{banned} belongs to the command line, yet these import it: {offending}"


def test_the_cli_rule_sees_cli_modules_and_library_modules_apart():
    assert is_cli_module(ROOT / "nmhw/cli/deploy.py") and is_cli_module(ROOT / "l2l/maml/cli.py")
    assert not is_cli_module(ROOT / "nmhw/deploy/chip.py")
    assert is_cli_module(ROOT / "l2l/cli/demo.py") and is_cli_module(ROOT / "nmhw/__main__.py")
    assert not is_cli_module(ROOT / "l2l/maml/report.py")
    assert not is_cli_module(ROOT / "l2l/demo.py")
    assert ROOT / "nmhw/deploy/chip.py" in library_modules()
