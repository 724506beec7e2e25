"""The stage numbers in the registration's module docstrings follow its running order (docs/registration.md)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
PACKAGE = REPO / "pipeline" / "registration"


def _documented_stages() -> list[tuple[str, set[str]]]:
    """(stage name, its modules) per row of the stage table in docs/registration.md, in running order."""
    text = (REPO / "docs" / "registration.md").read_text()
    table = text.split("| stage | module | what it does |", 1)[1].split("\n\n", 1)[0]
    rows = [line.split("|")[1:3] for line in table.strip().splitlines()[1:]]
    return [(name.strip(), set(re.findall(r"`([\w/]+\.py)`", modules))) for name, modules in rows]


def test_each_numbered_stage_docstring_names_its_row_of_the_stage_table():
    stages = _documented_stages()
    numbered = {}
    for module in sorted(PACKAGE.glob("*.py")):
        doc = ast.get_docstring(ast.parse(module.read_text())) or ""
        if m := re.match(r"Stage (\d+)(?:, ([^:]+))?:", doc):
            numbered[module.name] = (int(m.group(1)), m.group(2))
    assert len(numbered) >= 5, f"the stage modules no longer say their stage: {numbered}"
    for module, (number, name) in numbered.items():
        row_name, row_modules = stages[number - 1]
        assert module in row_modules and name == row_name, (
            f"{module} says it is stage {number} ({name}), but docs/registration.md's stage {number} is "
            f"{row_name} ({', '.join(sorted(row_modules))})"
        )
