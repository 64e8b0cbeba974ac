"""The architecture, read from the source: layers that import downwards only, no cycles, no private
name reached across modules, and functions short enough to read."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# A package imports only packages below it: the framework, then the shipped parts, then the recipes.
LAYERS = ("intersad", "components", "recipes", "benchmarks")
# The package's face resolves a shipped body's or method's name on first use (``intersad.make_fleet
# (body="cheetah")``): the one place the framework reaches up, lazily, never at import time.
FACE = "intersad/__init__.py"

# Private attributes of other objects a module may read, each with why (third-party constants the
# project must equal, and the standard library's public underscore names).
PRIVATE_ALLOWED = {
    ("components/bodies.py", "_RUN_SPEED"): "dm_control's task constant: the batched reward equals its task's",
    ("components/bodies.py", "_WALK_SPEED"): "as _RUN_SPEED",
    ("components/bodies.py", "_STAND_HEIGHT"): "as _RUN_SPEED",
    ("components/bodies.py", "_HOP_SPEED"): "as _RUN_SPEED",
    ("components/bodies.py", "_DEFAULT_TIME_LIMIT"): "as _RUN_SPEED",
    ("intersad/replay.py", "_len"): "torchrl's storage has no public setter of its length: the checkpoint's is the "
                                    "truth where the memory-mapped storage on disk holds more",
    ("benchmarks/calibrate_proxy.py", "_actions"): "argparse has no public list of a parser's options (the command "
                                                  "line printed back)",
    ("intersad/workers.py", "_exit"): "os._exit is public: a forked worker leaves without running its parent's "
                                      "exit handlers",
}
# Modules that may import a private module of a third-party package, each with why.
PRIVATE_MODULES_ALLOWED = {
    ("intersad/stacking.py", "torch._C._functorch"): "is_vmapped: torch has no public test for a tensor under vmap",
}
# Functions longer than MAX_LINES, each with why it stays whole.
MAX_LINES = 80
LONG_ALLOWED: dict[tuple[str, str], str] = {}


def _sources(*packages):
    for package in packages:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield path.relative_to(ROOT).as_posix(), ast.parse(path.read_text())


def _module(path: str) -> str:
    parts = Path(path).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported(tree: ast.AST):
    """``(module, name or None, node)`` for every import anywhere in ``tree`` (inside functions too)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, node
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                yield node.module, alias.name, node


def _project_modules():
    return {_module(path) for path, _ in _sources(*LAYERS)}


def test_every_import_points_down_the_layers():
    wrong = []
    for path, tree in _sources(*LAYERS):
        if path == FACE:
            continue
        layer = LAYERS.index(path.split("/")[0])
        for module, _, node in _imported(tree):
            top = module.split(".")[0]
            if top in LAYERS and LAYERS.index(top) > layer:
                wrong.append(f"{path}:{node.lineno} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_the_project_s_imports_have_no_cycle():
    modules = _project_modules()
    graph = {}
    for path, tree in _sources("intersad", "components"):
        me = _module(path)
        graph[me] = set()
        if path == FACE:
            continue
        for module, name, _ in _imported(tree):
            target = f"{module}.{name}" if f"{module}.{name}" in modules else module
            if target in modules and target != me:
                graph[me].add(target)
    list(graphlib.TopologicalSorter(graph).static_order())  # raises CycleError naming the cycle


def test_no_private_name_is_imported_across_modules():
    wrong = []
    for path, tree in _sources(*LAYERS):
        for module, name, node in _imported(tree):
            private_module = any(part.startswith("_") and not part.startswith("__") for part in module.split("."))
            if private_module and (path, module) not in PRIVATE_MODULES_ALLOWED:
                wrong.append(f"{path}:{node.lineno} imports the private module {module}")
            if name is not None and name.startswith("_") and not name.startswith("__"):
                wrong.append(f"{path}:{node.lineno} imports the private name {module}.{name}")
    assert not wrong, "\n".join(wrong)


def test_no_private_attribute_of_another_object_is_read():
    """``obj._x`` only on ``self``/``cls``/``super()``, or on another instance of the class that
    defines ``_x`` in the same module (an ``__eq__``'s ``other``)."""
    wrong = []
    for path, tree in _sources(*LAYERS):
        own = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)
               and isinstance(node.value, ast.Name) and node.value.id == "self"}
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")):
                continue
            value = node.value
            if isinstance(value, ast.Name) and value.id in ("self", "cls"):
                continue
            if isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id == "super":
                continue
            if isinstance(value, ast.Name) and value.id == "other" and node.attr in own:
                continue
            if (path, node.attr) not in PRIVATE_ALLOWED:
                wrong.append(f"{path}:{node.lineno} reads {ast.unparse(node)}")
    assert not wrong, "\n".join(wrong)


def test_no_function_is_longer_than_a_screen():
    long = []
    for path, tree in _sources("intersad", "recipes"):
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_LINES and (path, node.name) not in LONG_ALLOWED:
                    long.append(f"{path}:{node.lineno} {node.name}: {lines} lines")
    assert not long, "\n".join(long)


def test_the_allow_lists_hold_only_what_is_still_there():
    attributes = {(path, node.attr) for path, tree in _sources(*LAYERS) for node in ast.walk(tree)
                  if isinstance(node, ast.Attribute)}
    assert set(PRIVATE_ALLOWED) <= attributes
    imports = {(path, module) for path, tree in _sources(*LAYERS) for module, _, _ in _imported(tree)}
    assert set(PRIVATE_MODULES_ALLOWED) <= imports
