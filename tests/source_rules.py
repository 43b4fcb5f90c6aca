"""Rules checked over ncactl's own sources (file I/O in tests/test_store.py, seeds in
tests/test_seeding.py): one walk of the package, an allow-list with a reason per entry."""

from __future__ import annotations

import ast
from collections.abc import Callable, Iterator
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ncactl"

Rule = Callable[[ast.Call], str | None]
"""What a call breaks (a short name), or None."""


def breaches(path: Path, rule: Rule) -> list[str]:
    """``line: what`` for every call in the Python file at ``path`` that ``rule`` names."""
    return [f"{node.lineno}: {what}" for node in _calls(ast.parse(path.read_text())) if (what := rule(node))]


def offenders(rule: Rule, allowed: dict[str, str]) -> dict[str, list[str]]:
    """Module path (relative to ncactl/) -> its breaches, for every module that ``allowed`` does not
    name (a key names a module, ``report/stats.py``, or a whole package, ``report``)."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE)
        if str(relative) not in allowed and relative.parts[0] not in allowed and (hits := breaches(path, rule)):
            found[str(relative)] = hits
    return found


def rule_hits(rule: Rule, source: str, folder: Path) -> list[str]:
    """What ``rule`` names in ``source``, in order (to show that a rule can fail)."""
    path = folder / "module.py"
    path.write_text(source)
    return [hit.split(": ", 1)[1] for hit in breaches(path, rule)]


def _calls(tree: ast.AST) -> Iterator[ast.Call]:
    calls = [node for node in ast.walk(tree) if isinstance(node, ast.Call)]
    return iter(sorted(calls, key=lambda node: (node.lineno, node.col_offset)))
