"""The packages' shape: modules of one concern (at most 500 lines), functions of at most 80, layers that hold."""

from __future__ import annotations

import ast
import importlib
import re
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
        ("endodac_recipe/models", "endodac_recipe.objective.losses"),  # networks build the loss terms, not the losses
        ("endodac_recipe/models", "endodac_recipe.artifacts"),
        ("endodac_recipe/data", "endodac_recipe.training.trainer"),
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
    for module in ("evaluation/evaluate.py", "inference/predict.py", "artifacts/onnx.py", "artifacts/reader.py"):
        imports = _imported_modules(ROOT / "endodac_recipe" / module)
        assert "endodac_recipe.artifacts.loaded_model" in imports, module
        assert not any(name.startswith("endodac_recipe.artifacts.writer") for name in imports), module


# ------------------------------------------------------------------------------------------ import graph
#: The recipe's stage packages: what the command layer may import from (besides itself and the file utility).
STAGES = (
    "config",
    "data",
    "metrics",
    "models",
    "objective",
    "training",
    "artifacts",
    "evaluation",
    "inference",
    "foundation",
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_only(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
    )


def _imports(path: Path, known: set[str]) -> list[tuple[str, list[str]]]:
    """Every import statement of ``path`` that runs (module level and inside functions, not under TYPE_CHECKING):
    (the module it loads, the names taken from it), relative imports resolved, ``from pkg import submodule`` read
    as an import of the submodule."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, list[str]]] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if _type_checking_only(child):
                continue
            if isinstance(child, ast.Import):
                found.extend((alias.name, []) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - child.level + 1] if child.level else []
                module = ".".join([*base, *([child.module] if child.module else [])])
                for alias in child.names:
                    submodule = f"{module}.{alias.name}"
                    found.append((submodule, []) if submodule in known else (module, [alias.name]))
            visit(child)

    visit(ast.parse(path.read_text()))
    return found


def import_graph(paths: list[Path]) -> dict[str, set[str]]:
    """Module -> the package modules that importing it runs. Importing ``a.b.c`` runs the packages ``a`` and
    ``a.b`` first, except those that enclose the importer (they run before it, whatever it imports)."""
    known = {_module_name(p) for p in paths}
    graph: dict[str, set[str]] = {}
    for path in paths:
        name = _module_name(path)
        enclosing = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        edges: set[str] = set()
        for module, _ in _imports(path, known):
            if module not in known:
                continue
            parts = module.split(".")
            edges |= {".".join(parts[:i]) for i in range(1, len(parts))} - enclosing
            edges.add(module)
        graph[name] = edges - {name}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return cycles


def test_import_cycles_are_found_through_function_level_imports_and_packages(tmp_path: Path) -> None:
    files = {
        "pkg/__init__.py": "from pkg.writer import write\n",
        "pkg/writer.py": "def write():\n    from pkg.deploy import deploy\n",
        "pkg/deploy.py": "from pkg.layout import LAYOUT\n",
        "pkg/layout.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.writer import write\n",
        "other/__init__.py": "",
        "other/a.py": "from . import b\n",
        "other/b.py": "from other.a import x\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        graph = import_graph(sorted(tmp_path.rglob("*.py")))
    finally:
        ROOT = saved
    assert graph["pkg.writer"] == {"pkg.deploy"} and graph["pkg.layout"] == set()
    # pkg.deploy -> pkg.layout runs pkg/__init__ only for importers outside pkg: no cycle through the package here
    assert import_cycles(graph) == [["other.a", "other.b"]]
    graph["pkg.layout"].add("pkg")  # what `from pkg import write` in layout.py would add
    assert ["pkg", "pkg.deploy", "pkg.layout", "pkg.writer"] in import_cycles(graph)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycles_at_module_or_function_level(package: str) -> None:
    paths = sorted((ROOT / package).rglob("*.py"))
    graph = import_graph(paths)
    assert len(graph) > 10
    assert not import_cycles(graph), f"import cycles in {package}: {import_cycles(graph)}"


#: The recipe's packages from the top down (docs/recipe.md's picture): each imports only those after it.
LAYERS = (
    ("cli",),
    ("training.pipeline",),
    ("inference",),
    ("evaluation",),
    ("artifacts",),
    ("foundation", "training"),
    ("models",),
    ("objective",),
    ("data", "metrics"),
    ("config",),
    ("atomic_files",),
)


def _layer(module: str) -> int:
    name = module.removeprefix("endodac_recipe.")
    for depth, layer in enumerate(LAYERS):
        if any(name == part or name.startswith(part + ".") for part in layer if "." in part):
            return depth
    top = name.split(".")[0]
    return next(depth for depth, layer in enumerate(LAYERS) if top in layer)


def test_each_package_imports_only_the_layers_below_it() -> None:
    graph = import_graph(sorted((ROOT / "endodac_recipe").rglob("*.py")))
    entry_points = {f"endodac_recipe.{c}" for c in ("prepare", "train", "evaluate", "export", "infer")}
    upwards = sorted(
        f"{module} -> {other}"
        for module, others in graph.items()
        if module not in entry_points and module != "endodac_recipe"
        for other in others
        if other != "endodac_recipe" and _layer(other) < _layer(module)
    )
    assert not upwards, f"imports against the layers of docs/recipe.md: {upwards}"


def test_the_command_layer_imports_only_public_names_of_the_stage_packages() -> None:
    paths = sorted((ROOT / "endodac_recipe").rglob("*.py"))
    known = {_module_name(p) for p in paths}
    allowed = ("endodac_recipe.cli", "endodac_recipe.atomic_files", *(f"endodac_recipe.{s}" for s in STAGES))
    offenders = []
    for path in sorted((ROOT / "endodac_recipe" / "cli").glob("*.py")):
        for module, names in _imports(path, known):
            if not module.startswith("endodac_recipe"):
                continue
            stage = any(module == a or module.startswith(a + ".") for a in allowed)
            private = any(part.startswith("_") for part in module.split(".")) or any(n.startswith("_") for n in names)
            if not stage or private:
                offenders.append(f"{path.name}: {module} {names}")
    assert not offenders, offenders


def _dotted_references(text: str) -> set[str]:
    return set(re.findall(r"\b((?:endodac_recipe|dvlora)(?:\.[A-Za-z_]\w*)+)", text))


def _resolves(reference: str) -> bool:
    parts = reference.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            target: object = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for attribute in parts[cut:]:
            if not hasattr(target, attribute):
                return False
            target = getattr(target, attribute)
        return True
    return False


def test_every_dotted_name_in_the_code_and_the_docs_exists() -> None:
    """A module, class or function named as ``endodac_recipe.x.y`` / ``dvlora.x`` (docstrings, comments, docs,
    benchmarks) exists: nothing points at a module that moved."""
    texts = [p for p in _modules()] + sorted((ROOT / "docs").rglob("*.md")) + sorted((ROOT / "benchmarks").glob("*.py"))
    texts += [ROOT / "README.md", ROOT / "benchmarks" / "README.md"]
    references = {ref: path for path in texts for ref in _dotted_references(path.read_text())}
    references = {ref: path for ref, path in references.items() if not ref.endswith((".py", ".md"))}
    # train_step.py also imports the flat layout of earlier commits, for a --baseline-tree of one
    earlier = {f"endodac_recipe.{name}" for name in ("optimisers", "system", "trainer")}
    references = {
        ref: path for ref, path in references.items() if not (path.name == "train_step.py" and ref in earlier)
    }
    assert len(references) > 100
    missing = sorted(f"{ref} ({path.relative_to(ROOT)})" for ref, path in references.items() if not _resolves(ref))
    assert not missing, missing
