"""The package graph runs one way (docs/index.md, "The rooms"): plugins import only the plugin
API, drivers and estimators never import each other, and there are no import circles.

Read from the source with ``ast`` (every import, module-level or inside a function), with the
installed names (``drivers/`` is ``gatewayd.drivers``, ``estimators/`` is
``gatewayd.estimators``), so what static tools cannot see through the package-dir mapping is
checked here.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {"gatewayd": ROOT / "gatewayd", "gatewayd.drivers": ROOT / "drivers",
            "gatewayd.estimators": ROOT / "estimators"}
#: what a plugin may import of the core: errors, stream declarations, unit conversion, the
#: CAN frame vocabulary / batch I/O its emulator sends through, file specs (package:, paths), and
#: the supervision loops (reconnect backoff, fixed-rate ticker), and the state store's block types
#: and validity rule
PLUGIN_API = {"gatewayd.errors", "gatewayd.streams", "gatewayd.units", "gatewayd.canio", "gatewayd.rawio",
              "gatewayd.resources", "gatewayd.supervision", "gatewayd.state", "gatewayd.compiled"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, base in PACKAGES.items():
        for p in base.rglob("*.py"):
            rel = p.relative_to(base).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "gatewayd" and parts and parts[0] in ("drivers", "estimators"):
                continue
            out[name] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path, *, top_level_only: bool = False) -> set[str]:
    """gatewayd modules imported by ``name`` (absolute), resolving relative imports."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            for a in node.names:                       # `from . import frames`
                if f"{mod}.{a.name}" in MODULES:
                    found.add(f"{mod}.{a.name}")
    return {m for m in found if m == "gatewayd" or m.startswith("gatewayd.")}


@pytest.mark.parametrize("name", sorted(m for m in MODULES if m.startswith(("gatewayd.drivers", "gatewayd.estimators"))))
def test_plugins_import_only_the_plugin_api(name):
    own = "gatewayd.drivers" if name.startswith("gatewayd.drivers") else "gatewayd.estimators"
    bad = sorted(m for m in _imports(name, MODULES[name])
                 if not (m.startswith(own) or m in PLUGIN_API))
    assert not bad, f"{name} imports {bad}: plugins may import {sorted(PLUGIN_API)} and their own package"


def test_no_import_circles():
    graph = {n: {m for m in _imports(n, p, top_level_only=True) if m in MODULES and m != n}
             for n, p in MODULES.items()}
    # a package's __init__ importing its own submodules is not a circle of the data path
    for n in graph:
        graph[n] = {m for m in graph[n] if not (MODULES[n].name == "__init__.py" and m.startswith(n + "."))}
    seen: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        seen[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if seen.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import circle: " + " → ".join(cycle))
            if m not in seen:
                visit(m)
        stack.pop()
        seen[n] = 2

    for n in sorted(graph):
        if n not in seen:
            visit(n)


def test_the_contract_test_sees_a_violation(tmp_path):
    """The checker itself: a plugin module importing the codec and the loader is caught."""
    p = tmp_path / "driver.py"
    p.write_text("from gatewayd import codec\nfrom gatewayd.yamlconf import LocatedError\n"
                 "def f():\n    from ..cia402.frames import SYNC_ID\n")
    got = _imports("gatewayd.drivers.x.driver", p)
    assert {"gatewayd", "gatewayd.yamlconf", "gatewayd.drivers.cia402.frames"} <= got
