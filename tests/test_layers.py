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
    broken = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in files
        for name in sorted(imported_modules(path))
        if any(name == banned or name.startswith(banned + ".") for banned in RULES[layer])
    ]
    assert not broken, "\n".join(broken)


def test_the_rule_catches_an_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from workbench.app.robot import bridge_pose\n    import models.flex_data\n")
    assert {"workbench.app.robot", "models.flex_data"} <= imported_modules(bad)


MAX_FUNCTION_LINES = 120
MAX_FUNCTION_PARAMETERS = 20


def test_no_function_outside_tests_is_longer_than_120_lines_or_takes_more_than_20_parameters():
    """Issue 14's bound on a function a newcomer must read at once (a Warp kernel included)."""
    too_big = []
    for layer in ("sim", "models", "workbench"):
        for path in sorted((ROOT / layer).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    a = node.args
                    params = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
                    lines = node.end_lineno - node.lineno + 1
                    if lines > MAX_FUNCTION_LINES or params > MAX_FUNCTION_PARAMETERS:
                        too_big.append(
                            f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {lines} lines, {params} parameters"
                        )
    assert not too_big, "\n".join(too_big)
