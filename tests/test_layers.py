"""The package's layers: every module belongs to one, and nothing imports upward (docs/architecture.md).

Imports are read from the source (lazy imports inside functions included), so a layer violation
fails here even where it would only show at run time.
"""

import ast
import importlib
from pathlib import Path

import pytest

import ppo_nerf

ROOT = Path(ppo_nerf.__file__).parent

LAYERS = [
    # 0: what everything may use
    ["ppo_nerf", "ppo_nerf.errors", "ppo_nerf.exit_codes", "ppo_nerf.files", "ppo_nerf.mlp", "ppo_nerf.adam", "ppo_nerf.collectives",
     "ppo_nerf.choices"],
    # 1: the vocabulary and the building blocks
    ["ppo_nerf.rays", "ppo_nerf.space", "ppo_nerf.rendering", "ppo_nerf.losses", "ppo_nerf.data", "ppo_nerf.encodings", "ppo_nerf.rl",
     "ppo_nerf.capture"],
    # 2: the components
    ["ppo_nerf.fields", "ppo_nerf.samplers"],
    # 3-5: composed into a model, built from a config, saved and loaded as a run
    ["ppo_nerf.configs", "ppo_nerf.sizes"],
    ["ppo_nerf.models"],
    ["ppo_nerf.checkpoints", "ppo_nerf.pipeline"],
    # 6-9: what is done with runs
    ["ppo_nerf.eval"],
    ["ppo_nerf.engine"],
    ["ppo_nerf.web"],
    ["ppo_nerf.bench"],
    # 10: the command line
    ["ppo_nerf.cli", "ppo_nerf.commands", "ppo_nerf.__main__"],
]
"""Bottom up. A module belongs to the deepest entry that is it or a package above it."""


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = sorted(module_name(p) for p in ROOT.rglob("*.py"))


def layer_of(name: str) -> int:
    best, best_len = None, -1
    for i, entries in enumerate(LAYERS):
        for entry in entries:
            if (name == entry or name.startswith(entry + ".")) and len(entry) > best_len:
                best, best_len = i, len(entry)
    if best is None:
        raise AssertionError(f"{name} is in no layer: add it to LAYERS and docs/architecture.md")
    return best


def imports_of(name: str) -> set[str]:
    """The ppo_nerf modules ``name`` imports anywhere in its source (relative imports resolved)."""
    path = ROOT.parent / (name.replace(".", "/") + ".py")
    if not path.is_file():
        path = ROOT.parent / name.replace(".", "/") / "__init__.py"
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            # `from ppo_nerf import x` may name a submodule
            found |= {f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in MODULES}
    return {m for m in found if m == "ppo_nerf" or m.startswith("ppo_nerf.")}


@pytest.mark.parametrize("name", MODULES)
def test_module_imports_and_imports_nothing_above_its_layer(name):
    importlib.import_module(name) if name != "ppo_nerf.__main__" else None
    mine = layer_of(name)
    upward = sorted(f"{m} (layer {layer_of(m)})" for m in imports_of(name) if layer_of(m) > mine)
    assert not upward, f"{name} (layer {mine}) imports upward: {', '.join(upward)}"


def test_no_import_cycles():
    graph = {m: {i for i in imports_of(m) if i in MODULES and i != m} for m in MODULES}
    # Importing a package's submodule runs the package's __init__ first: not a dependency on its own
    # submodules, so edges from a package to its own children are left out.
    graph = {m: {i for i in deps if not i.startswith(m + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycle = path[path.index(d):] + [d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        path.pop()
        state[m] = 2

    for m in MODULES:
        if m not in state:
            visit(m)


def test_every_layer_entry_exists():
    for entries in LAYERS:
        for entry in entries:
            assert any(m == entry or m.startswith(entry + ".") for m in MODULES), f"{entry} names no module"
