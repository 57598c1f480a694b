"""Only l2l's command-line modules draw with rich; the library reports through callbacks and
returns data, so it runs the same without a terminal."""

from __future__ import annotations

import ast
from pathlib import Path

import l2l

PACKAGE = Path(l2l.__file__).resolve().parent


def _imports_rich(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "rich" for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "rich":
            return True
    return False


def _is_cli(path: Path) -> bool:
    relative = path.relative_to(PACKAGE)
    return relative.name == "cli.py" or "cli" in relative.parts[:-1]


def test_rich_only_in_cli_modules():
    offending = [
        str(p.relative_to(PACKAGE))
        for p in sorted(PACKAGE.rglob("*.py"))
        if _imports_rich(p) and not _is_cli(p)
    ]
    assert not offending, f"rich outside cli.py or a cli/ package: {offending}"
