"""Every public class says what it is, and every field of a config dataclass has its own docstring
(the string literal right after it, as nerfstudio and tyro read them)."""

import ast
from pathlib import Path

import pytest

import ppo_nerf

ROOT = Path(ppo_nerf.__file__).parent
FILES = sorted(ROOT.rglob("*.py"))


def _classes():
    for path in FILES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                yield path.relative_to(ROOT.parent), node


def _is_dataclass(node: ast.ClassDef) -> bool:
    return any((isinstance(d, ast.Name) and d.id == "dataclass") or
               (isinstance(d, ast.Call) and getattr(d.func, "id", None) == "dataclass") for d in node.decorator_list)


@pytest.mark.parametrize("path, node", [(p, n) for p, n in _classes() if not n.name.startswith("_")],
                         ids=lambda v: v.name if isinstance(v, ast.ClassDef) else str(v))
def test_public_class_has_a_docstring(path, node):
    assert ast.get_docstring(node), f"{path}: class {node.name} has no docstring"


@pytest.mark.parametrize("path, node", [(p, n) for p, n in _classes() if n.name.endswith("Config") and _is_dataclass(n)],
                         ids=lambda v: v.name if isinstance(v, ast.ClassDef) else str(v))
def test_every_config_field_has_its_own_docstring(path, node):
    missing = fields_without_docstring(node)
    assert not missing, f"{path}: {node.name} fields without a docstring of their own: {', '.join(missing)}"


def fields_without_docstring(node: ast.ClassDef) -> list[str]:
    body, missing = node.body, []
    for i, stmt in enumerate(body):
        if isinstance(stmt, ast.AnnAssign):
            nxt = body[i + 1] if i + 1 < len(body) else None
            if not (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                missing.append(stmt.target.id)
            elif nxt.value.value.strip().startswith("...") or nxt.value.value.rstrip().endswith("..."):
                missing.append(f"{stmt.target.id} (its docstring continues another field's)")
    return missing


def test_the_field_check_finds_a_missing_or_run_on_docstring():
    src = ('@dataclass\nclass XConfig:\n    """X."""\n    a: int = 1\n    """A."""\n    b: int = 2\n'
           '    c: int = 3\n    """From c..."""\n    d: int = 4\n    """...to d."""\n')
    node = ast.parse(src).body[0]
    assert fields_without_docstring(node) == ["b", "c (its docstring continues another field's)",
                                              "d (its docstring continues another field's)"]
    names = {n.name for _, n in _classes() if n.name.endswith("Config")}
    assert {"RunConfig", "TrainConfig", "PPOSamplerConfig", "OccupancyGridConfig", "HashGridConfig"} <= names
