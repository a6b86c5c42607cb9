"""The packages' shape: modules of one concern (at most 500 lines), functions of at most 80, layers that hold."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("dvlora", "endodac_recipe")
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 500, 80


def _modules() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def function_lengths(source: str) -> dict[str, int]:
    """Lines of every function and method of ``source`` (``Class.method``), its docstring not counted."""
    lengths: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = child.end_lineno - child.lineno + 1
                first = child.body[0]
                if (
                    isinstance(first, ast.Expr)
                    and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)
                ):
                    lines -= first.end_lineno - first.lineno + 1
                lengths[prefix + child.name] = lines
                visit(child, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return lengths


def test_function_lengths_counts_lines_without_the_docstring() -> None:
    source = (
        'def f(x):\n    """Doc\n    more."""\n    y = x\n    return y\n\n\nclass A:\n    def g(self):\n        pass\n'
    )
    assert function_lengths(source) == {"f": 3, "A.g": 2}


def test_every_module_has_at_most_500_lines() -> None:
    modules = _modules()
    assert len(modules) > 40
    long = {str(p.relative_to(ROOT)): n for p in modules if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them by concern): {long}"


def test_every_function_has_at_most_80_lines_docstring_aside() -> None:
    long = {
        f"{p.relative_to(ROOT)}:{name}": n
        for p in _modules()
        for name, n in function_lengths(p.read_text()).items()
        if n > MAX_FUNCTION_LINES
    }
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: {long}"


def _imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("dvlora", "endodac_recipe"),  # the PEFT method stands alone
        ("endodac_recipe/models", "endodac_recipe.losses"),  # networks build the loss terms, not the losses
        ("endodac_recipe/models", "endodac_recipe.exports"),
        ("endodac_recipe/data", "endodac_recipe.trainer"),
    ],
)
def test_layers_do_not_import_upwards(folder: str, forbidden: str) -> None:
    offenders = [
        str(p.relative_to(ROOT))
        for p in sorted((ROOT / folder).rglob("*.py"))
        if any(name == forbidden or name.startswith(forbidden + ".") for name in _imported_modules(p))
    ]
    assert not offenders, f"{folder} imports {forbidden}: {offenders}"


def test_evaluation_inference_and_export_share_the_loaded_model_handle() -> None:
    for module in ("evaluation.py", "inference.py", "deploy.py", "exports/reader.py"):
        imports = _imported_modules(ROOT / "endodac_recipe" / module)
        assert "endodac_recipe.loaded_model" in imports, module
        assert not any(name.startswith("endodac_recipe.exports.writer") for name in imports), module
