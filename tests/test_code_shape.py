"""Modules and functions stay small enough to read (docs/ARCHITECTURE.md): no module of the
package over 400 lines and no function over 80, unless its docstring says why, in a paragraph
that starts with "Why this is long:"."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80
REASON = "Why this is long:"


def _sources() -> list[Path]:
    return sorted((REPO / "uravatar").rglob("*.py"))


def test_no_module_is_long_without_a_reason():
    long = []
    for path in _sources():
        text = path.read_text()
        lines = text.count("\n")
        if lines > MAX_MODULE_LINES and REASON not in (ast.get_docstring(ast.parse(text)) or ""):
            long.append(f"{path.relative_to(REPO)}: {lines} lines")
    assert not long, f"modules over {MAX_MODULE_LINES} lines with no '{REASON}' paragraph:\n" + "\n".join(
        long
    )


def test_no_function_is_long_without_a_reason():
    long = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES and REASON not in (ast.get_docstring(node) or ""):
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines with no '{REASON}' paragraph:\n" + "\n".join(
        long
    )
