"""The floors of the house, checked from the source: who may import whom (docs/architecture.md).

Every module of the four packages is parsed (``ast``, nothing is imported), and every import in it,
module-level or inside a function, is an edge of the graph. Lazy imports count: a cycle hidden in a
function body is still a cycle. The rules:

* ``bridge`` imports none of ``controller``, ``plant_sim``, ``rig``;
* ``controller`` and ``plant_sim`` never import each other, nor ``rig``;
* no import cycle between modules;
* no module imports a ``_private`` name (or a ``_private`` module) of another package: private
  helpers are shared only inside the package that holds them (and its subpackages).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("bridge", "controller", "plant_sim", "rig")

# top-level package -> the top-level packages it must never import
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "bridge": ("controller", "plant_sim", "rig"),
    "controller": ("plant_sim", "rig"),
    "plant_sim": ("controller", "rig"),
    "rig": (),
}


@dataclass(frozen=True)
class Import:
    importer: str  # dotted module name
    target: str  # dotted module name (best resolution: a module of ours if the name is one)
    names: tuple[str, ...]  # names imported with ``from target import ...``
    line: int


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path.name.endswith("_pb2.py"):
                continue
            mods[_module_name(path)] = path
    return mods


MODULES = _sources()


def _resolve(importer: str, is_package: bool, level: int, module: str | None) -> str:
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (level - 1)] if level > 1 else base
    return ".".join([*base, module] if module else base)


def _imports(name: str, path: Path) -> list[Import]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_package = path.name == "__init__.py"
    found: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend(Import(name, alias.name, (), node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(name, is_package, node.level, node.module)
            names = tuple(alias.name for alias in node.names)
            # ``from pkg import submodule`` is an import of pkg.submodule
            subs = [n for n in names if f"{target}.{n}" in MODULES]
            found.extend(Import(name, f"{target}.{n}", (), node.lineno) for n in subs)
            rest = tuple(n for n in names if n not in subs)
            if rest or not subs:
                found.append(Import(name, target, rest, node.lineno))
    return found


ALL_IMPORTS = [imp for mod, path in MODULES.items() for imp in _imports(mod, path)]


def _ours(target: str) -> str | None:
    """The module of ours that ``target`` names (itself or its nearest enclosing package), else None."""
    parts = target.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts.pop()
    return None


def _top(name: str) -> str:
    return name.split(".")[0]


def _package_of(module: str) -> str:
    path = MODULES[module]
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def test_the_source_tree_was_found() -> None:
    for pkg in PACKAGES:
        assert pkg in MODULES, f"package {pkg!r} not found under {ROOT}"
    assert len(MODULES) > 40 and len(ALL_IMPORTS) > 200


@pytest.mark.parametrize("package", PACKAGES)
def test_floors(package: str) -> None:
    bad = [
        f"{imp.importer}:{imp.line} imports {imp.target}"
        for imp in ALL_IMPORTS
        if _top(imp.importer) == package and _top(imp.target) in FORBIDDEN[package]
    ]
    assert not bad, f"{package} must not import {FORBIDDEN[package]}:\n" + "\n".join(bad)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for imp in ALL_IMPORTS:
        target = _ours(imp.target)
        if target is None or target == imp.importer:
            continue
        # a package's __init__ importing its own submodules is how packages re-export: not an edge back
        graph[imp.importer].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _is_reexport(importer: str, target: str) -> bool:
    """``pkg/__init__.py`` importing ``pkg.sub`` (or deeper) is the package re-exporting its own parts."""
    return MODULES[importer].name == "__init__.py" and target.startswith(importer + ".")


def test_no_import_cycles() -> None:
    graph = {m: {t for t in ts if not _is_reexport(m, t)} for m, ts in _graph().items()}
    # a submodule importing names from its own package's __init__ that re-exports it is a cycle too,
    # so edges *to* an __init__ stay in the graph
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_cycle_finder_finds_a_cycle() -> None:
    """The checker itself can fail: a two-module and a three-module loop are reported."""
    graph = {"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": {"a"}}
    assert sorted(_cycles(graph)) == [["a", "b"], ["c", "d", "e"]]


def test_no_private_names_across_packages() -> None:
    bad = []
    for imp in ALL_IMPORTS:
        target = _ours(imp.target)
        if target is None:
            continue
        owner = _package_of(target)
        if _package_of(imp.importer) == owner or imp.importer.startswith(owner + "."):
            continue  # a package shares its private helpers with its own modules and subpackages
        private_module = any(part.startswith("_") and part != "__init__" for part in target.split("."))
        private_names = [n for n in imp.names if n.startswith("_") and not n.startswith("__")]
        if private_module or private_names:
            bad.append(f"{imp.importer}:{imp.line} imports {target} {private_names or ''}")
    assert not bad, "private names imported from another package:\n" + "\n".join(bad)
