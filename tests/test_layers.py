"""The import rule between layers (ARCHITECTURE.md, issue 14): sim/ imports neither models nor
workbench; models/ never imports workbench; workbench/bridge/ imports none of sim, models or
workbench.app (the bridge runs beside a real arm with nothing else installed). Checked on the
source's import statements, module-level and inside functions alike."""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
RULES = {
    "sim": ("models", "workbench"),
    "models": ("workbench",),
    "workbench/bridge": ("sim", "models", "workbench.app", "workbench.trial", "workbench.perception"),
}


def imported_modules(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("layer", sorted(RULES))
def test_no_layer_imports_a_layer_above_it(layer):
    files = sorted((ROOT / layer).rglob("*.py"))
    assert files, f"no sources under {layer}"
    broken = [f"{path.relative_to(ROOT)} imports {name}"
              for path in files for name in sorted(imported_modules(path))
              if any(name == banned or name.startswith(banned + ".") for banned in RULES[layer])]
    assert not broken, "\n".join(broken)


def test_the_rule_catches_an_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from workbench.app.robot import bridge_pose\n    import models.flex_data\n")
    assert {"workbench.app.robot", "models.flex_data"} <= imported_modules(bad)
