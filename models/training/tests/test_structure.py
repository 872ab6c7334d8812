"""The trainer's modules import each other in one direction only: the layer order its package
docstring lists (so no import cycle), function-level imports included."""
from __future__ import annotations

import ast
from pathlib import Path

import touchwalker_train

PACKAGE = Path(touchwalker_train.__file__).parent
LAYERS = ["contract", "data", "fk", "losses", "model", "export", "train", "quantize"]


def imported_modules(path: Path) -> set[str]:
    """The package modules `path` imports anywhere (`from . import x`, `from .x import y`, absolute)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level == 1 and not module:
                found.update(alias.name for alias in node.names)
            elif node.level == 1:
                found.add(module.split(".")[0])
            elif module.startswith("touchwalker_train."):
                found.add(module.split(".")[1])
            elif module == "touchwalker_train":
                found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names if a.name.startswith("touchwalker_train."))
    return found


def test_every_module_is_in_the_layer_list():
    assert sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__") == sorted(LAYERS)


def test_modules_import_only_the_layers_below_them():
    for rank, name in enumerate(LAYERS):
        for used in imported_modules(PACKAGE / f"{name}.py"):
            assert used in LAYERS, f"{name} imports unknown module {used}"
            assert LAYERS.index(used) < rank, f"{name} imports {used}, which is not below it: {LAYERS}"


def test_the_check_sees_function_level_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from .train import evaluate\n    from . import data\n")
    assert imported_modules(source) == {"train", "data"}
