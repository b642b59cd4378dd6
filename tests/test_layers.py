"""The package's import graph: layers in order, no cycle, no import up the layers.

Built statically with ``ast`` from every ``import`` in ``toolkit/``, the ones inside functions
and under ``TYPE_CHECKING`` included, so a lazy import cannot hide an edge.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "toolkit"

#: The layers, bottom first. A module may import from its own layer or from a layer below.
LAYERS = ("core", "model", "problem", "tickqp", "reference", "methods", "sim", "analysis",
          "experiments", "apps")
MAX_LINES = 600


def _module_name(path: Path) -> str:
    parts = ("toolkit",) + path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every toolkit module that ``path`` imports (absolute or relative)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "toolkit")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "toolkit":
                continue
            out.add(mod)
            # ``from toolkit.core import cache`` imports the module toolkit.core.cache
            out.update(f"{mod}.{a.name}" for a in node.names if _exists(f"{mod}.{a.name}"))
    out.discard(name)
    return out


def _exists(module: str) -> bool:
    rel = Path(*module.split(".")[1:])
    return (ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__init__.py").is_file()


@functools.cache
def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(ROOT.rglob("*.py"))}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def test_every_module_is_in_a_layer():
    loose = [m for m in _graph() if _layer(m) is None and m not in ("toolkit", "toolkit.__main__")]
    assert loose == []


def test_no_import_up_the_layers():
    up = []
    for mod, deps in _graph().items():
        lm = _layer(mod)
        if lm is None:
            continue
        up += [f"{mod} -> {d}" for d in deps if d == "toolkit" or (_layer(d) or 0) > lm]
    assert up == []


def test_no_cycle():
    full = _graph()
    graph = {m: {d for d in deps if d in full} for m, deps in full.items()}
    # a package's __init__ importing its own submodules is how Python packages work; an
    # edge back from a submodule to its package __init__ would be a cycle and is counted.
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == []


@pytest.mark.parametrize("path", sorted(ROOT.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_module_size(path: Path):
    assert len(path.read_text(encoding="utf-8").splitlines()) <= MAX_LINES
