"""The package layout: rooms by stage, imports only downwards, the command line on top.

Every module under ``leafpipe/`` is parsed with :mod:`ast` (nothing is imported), and each
``import``/``from ... import`` statement, wherever it stands (module level, inside functions,
under ``TYPE_CHECKING``), is resolved to a leafpipe module and its room. The ranks, lowest first::

    base (errors, frames, atomic, backend, rng, colour, progress, the package itself)
      < scene < config < motion < sim < render = usd < farm < bench < cli

A module may import its own room, or a room of lower rank; the base modules may import each other;
render and usd never import each other. Inside render (subpackages are room render), the outputs
(``render/outputs/``) import neither the tracing (``render/tracing/``) nor the frame loop at
render's top, and the tracing does not import the frame loop. ``leafpipe/__main__.py`` (``python -m leafpipe``) is the
command line's entry point, like the ``leafpipe = leafpipe.cli:main`` console script, and ranks
above cli. Imports must be static statements (no ``importlib``, ``import_module`` or
``__import__``), so that this test sees every one, and the parser is built explicitly (no access to
argparse's private attributes).

The same imports, file to file (``from leafpipe.sim import kernels`` is an edge to
``leafpipe/sim/kernels.py``, ``from leafpipe.sim import LeafSim`` one to ``leafpipe/sim/__init__.py``),
make a graph with no cycle: an import inside a function or under ``TYPE_CHECKING`` is an edge like a
module-level one, so a circle cannot hide in a function-level import.
"""

from __future__ import annotations

import ast
import functools
import tomllib
from pathlib import Path

import pytest

from conftest import ROOT

PKG = ROOT / "leafpipe"
BASE = ("errors", "frames", "atomic", "backend", "rng", "colour", "progress")
RANK = {**{name: 0 for name in BASE}, "": 0,        # "": the package's own __init__
        "scene": 1, "config": 2, "motion": 3, "sim": 4, "render": 5, "usd": 5,
        "farm": 6, "bench": 7, "cli": 8, "__main__": 9}
ARGPARSE_PRIVATE = {"_actions", "_SubParsersAction", "_option_string_actions", "_action_groups",
                    "_subparsers", "_choices_actions", "_name_parser_map", "_registries",
                    "_positionals", "_optionals", "_mutually_exclusive_groups", "_get_positional_actions",
                    "_get_optional_actions"}


def _modules() -> list[Path]:
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def _dotted(path: Path) -> str:
    """``leafpipe/sim/kernels.py`` -> ``leafpipe.sim.kernels``; ``leafpipe/sim/__init__.py`` -> ``leafpipe.sim``."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(dotted: str) -> bool:
    rel = Path(*dotted.split("."))
    return (ROOT / rel).is_dir() or (ROOT / rel).with_suffix(".py").is_file()


def _room(dotted: str) -> str:
    """The room of a leafpipe module: ``leafpipe.sim.kernels`` -> ``sim``; ``leafpipe`` -> ``""``."""
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 else ""


def _targets(path: Path, node: ast.AST) -> list[str]:
    """The leafpipe modules an import statement loads (``from leafpipe import x`` is module
    ``leafpipe.x`` when ``x`` is a module, else the package)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "leafpipe"]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:
        package = _dotted(path).split(".")
        if path.name != "__init__.py":
            package = package[:-1]
        base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    if base.split(".")[0] != "leafpipe":
        return []
    out = []
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        out.append(sub if _is_module(sub) else base)
    return out


def _where(path: Path, node: ast.AST) -> str:
    return f"{path.relative_to(ROOT)}:{node.lineno}"


def _allowed(src: str, dst: str) -> bool:
    if src == dst or (src in BASE or src == "") and (dst in BASE or dst == ""):
        return True
    return RANK[src] > RANK[dst]


@functools.cache
def _nodes() -> tuple[tuple[Path, ast.AST], ...]:
    """Every AST node of every module, with its file (parsed once per session)."""
    out = []
    for path in _modules():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        out.extend((path, node) for node in ast.walk(tree))
    return tuple(out)


def _walk():
    return iter(_nodes())


def _imports():
    """(file, its room, import node, the leafpipe modules it loads) for every import statement."""
    for path, node in _nodes():
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield path, _room(_dotted(path)), node, _targets(path, node)


def _graph() -> dict[str, set[str]]:
    """Module -> the leafpipe modules it imports (module- and function-level, ``TYPE_CHECKING``
    included), file to file."""
    graph: dict[str, set[str]] = {_dotted(p): set() for p in _modules()}
    for path, _, _, targets in _imports():
        graph[_dotted(path)].update(t for t in targets if t in graph and t != _dotted(path))
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: one per strongly connected component with more than one
    module (Tarjan), each listed from its smallest name along a shortest way round."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_round_trip(graph, comp) for comp in sorted(components)]


def _round_trip(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """A shortest cycle through ``comp[0]`` inside the component (breadth first)."""
    start, members = comp[0], set(comp)
    parents: dict[str, str] = {}
    todo = [start]
    while todo:
        nxt = []
        for v in todo:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parents[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in parents:
                    parents[w] = v
                    nxt.append(w)
        todo = nxt
    return comp


def test_no_import_cycles():
    graph = _graph()
    assert sum(map(len, graph.values())) > 100, "the resolver misses imports"
    cycles = _cycles(graph)
    assert not cycles, "import cycles (module- or function-level):\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_cycle_finder_itself():
    """The finder sees a circle through a function-level import and a TYPE_CHECKING one, and
    nothing in a chain."""
    chain = {"a": {"b"}, "b": {"c"}, "c": set()}
    assert _cycles(chain) == []
    assert _cycles({**chain, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"c"}}) == [["a", "b", "a"]]
    src = "def f():\n    from leafpipe.sim import wind\n"
    tree = ast.parse(src)
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom))
    assert _targets(PKG / "sim" / "params.py", node) == ["leafpipe.sim.wind"]


def test_every_room_is_ranked():
    rooms = {_room(_dotted(p)) for p in _modules()}
    assert rooms <= set(RANK), f"rooms without a rank: {sorted(rooms - set(RANK))}"


def test_imports_go_down_the_ranks():
    bad, seen = [], 0
    for path, src, node, targets in _imports():
        for dst_module in targets:
            seen += 1
            dst = _room(dst_module)
            if dst not in RANK:
                bad.append(f"{_where(path, node)}: imports {dst_module} (no such room)")
            elif not _allowed(src, dst):
                bad.append(f"{_where(path, node)}: {src or 'leafpipe'} imports {dst_module}")
    assert seen > 100, f"only {seen} leafpipe imports found: the resolver misses some"
    assert not bad, "imports against the layout:\n" + "\n".join(bad)


def _render_part(dotted: str) -> str:
    """``leafpipe.render.tracing.x`` -> ``tracing``, ``leafpipe.render.outputs.x`` -> ``outputs``,
    ``leafpipe.render.frame`` -> ``top``; "" outside render."""
    parts = dotted.split(".")
    if parts[:2] != ["leafpipe", "render"] or len(parts) < 3:
        return ""
    return parts[2] if parts[2] in ("tracing", "outputs") else "top"


def test_render_outputs_and_tracing_stay_apart():
    may_not = {"outputs": {"tracing", "top"}, "tracing": {"top"}}
    bad, seen = [], 0
    for path, _, node, targets in _imports():
        src = _render_part(_dotted(path))
        for dst in targets:
            seen += src in may_not
            if _render_part(dst) in may_not.get(src, ()):
                bad.append(f"{_where(path, node)}: render {src} imports {dst}")
    assert seen > 10, f"only {seen} imports from render's rooms found"
    assert not bad, "\n".join(bad)


def test_nothing_outside_cli_imports_cli():
    entry = PKG / "__main__.py"
    bad = [f"{_where(path, node)}: imports {dst}" for path, src, node, targets in _imports()
           if src != "cli" and path != entry for dst in targets if _room(dst) == "cli"]
    assert not bad, "\n".join(bad)


def _dynamic_import(node: ast.AST) -> str | None:
    if isinstance(node, ast.Import):
        return next((a.name for a in node.names if a.name.split(".")[0] == "importlib"), None)
    if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "importlib":
        return f"from {node.module} import"
    if isinstance(node, ast.Call):
        f = node.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
        if name in ("__import__", "import_module", "spec_from_file_location", "entry_points"):
            return f"{name}()"
    return None


def test_imports_are_static():
    bad = [f"{_where(path, node)}: {what}" for path, node in _walk()
           if (what := _dynamic_import(node)) is not None]
    assert not bad, "dynamic imports (write an import statement):\n" + "\n".join(bad)


def _argparse_private(node: ast.AST) -> str | None:
    if isinstance(node, ast.Attribute):
        if node.attr in ARGPARSE_PRIVATE:
            return f".{node.attr}"
        if isinstance(node.value, ast.Name) and node.value.id == "argparse" and node.attr.startswith("_"):
            return f"argparse.{node.attr}"
    if isinstance(node, ast.ImportFrom) and node.module == "argparse":
        private = [a.name for a in node.names if a.name.startswith("_")]
        return f"from argparse import {', '.join(private)}" if private else None
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "setattr", "hasattr", "delattr") and len(node.args) > 1
            and isinstance(node.args[1], ast.Constant) and node.args[1].value in ARGPARSE_PRIVATE):
        return f"{node.func.id}(..., {node.args[1].value!r})"
    return None


def test_no_argparse_internals():
    bad = [f"{_where(path, node)}: {what}" for path, node in _walk()
           if (what := _argparse_private(node)) is not None]
    assert not bad, "argparse private attributes:\n" + "\n".join(bad)


def test_flat_layout_and_packaged_rooms():
    assert not (ROOT / "src").exists(), "flat layout: the package is ./leafpipe, no src/"
    rooms = {_dotted(p.parent) for p in PKG.rglob("__init__.py") if "__pycache__" not in p.parts}
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    assert set(config["packages"]) == rooms | {"leafpipe._dataset"}
    assert config["package-dir"] == {"leafpipe._dataset": "dataset"}


@pytest.mark.parametrize("src,dst,ok", [
    ("cli", "bench", True), ("sim", "motion", True), ("errors", "rng", True), ("", "errors", True),
    ("sim", "sim", True), ("render", "usd", False), ("usd", "render", False),
    ("motion", "sim", False), ("scene", "config", False), ("errors", "scene", False),
])
def test_rank_rule_itself(src, dst, ok):
    assert _allowed(src, dst) is ok


def test_resolver_sees_relative_and_from_imports():
    """The resolver maps the import forms found in the tree to modules (checked on real paths)."""
    kernels = PKG / "sim" / "kernels.py"
    sim_init = PKG / "sim" / "__init__.py"
    cases = [
        (kernels, "from . import streams", ["leafpipe.sim.streams"]),
        (kernels, "from ..motion.dataset import load_dataset", ["leafpipe.motion.dataset"]),
        (sim_init, "from .quads import QuadBuffers", ["leafpipe.sim.quads"]),
        (kernels, "from leafpipe import backend, __version__", ["leafpipe.backend", "leafpipe"]),
        (kernels, "import leafpipe.cli.app as app", ["leafpipe.cli.app"]),
        (kernels, "import numpy as np", []),
    ]
    for path, text, expect in cases:
        node = ast.parse(text).body[0]
        assert _targets(path, node) == expect, text
