"""The package's imports follow the stages of docs/design.md section 6: no cycle, no stage importing a later one.

The import graph is read from the source with ``ast`` (nothing is imported), over
``svbrdf_tool/`` and ``models/export/`` (installed as ``svbrdf_tool.export``), every
import counted, those inside functions too: an import moved into a function still
makes its module depend on the other.  An import inside a function must say why in a
comment on its line or the line above (it keeps torch, Ray or another optional
library out of the modules that do not need it); every stage but ``cli`` is held to
that (:data:`COMMENTED_STAGES`).  Imports under ``if TYPE_CHECKING:`` are
annotations only, never run, and are no edge.
"""

from __future__ import annotations

import ast
import tokenize
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"svbrdf_tool": ROOT / "svbrdf_tool", "svbrdf_tool.export": ROOT / "models" / "export"}

# The stages in the order data flows (docs/design.md sections 5 and 6); each names the top-level
# modules and subpackages of svbrdf_tool it holds ("" is the package's own __init__, the library's
# entry points).  A module may import from its own stage (without a cycle) and from earlier ones.
STAGES = (
    ("foundation", {"_version", "errors", "schema", "safety", "io", "progress", "outdir", "_pools", "_heap", "blockwise"}),
    ("device", {"device", "patterns"}),
    ("physics", {"physics"}),
    ("fitting", {"fitting"}),
    ("inference/outputs", {"inference", "svbrdf", "outputs", "compare", "viz"}),
    ("capture/training", {"capture", "training", "simulate"}),
    ("reconstruct", {"reconstruct", "chunks", "chunkstore", "report", "dist", "batch", "relight", "export"}),
    ("cli", {"cli", ""}),
)
STAGE_OF = {part: i for i, (_, parts) in enumerate(STAGES) for part in parts}
COMMENTED_STAGES = {name for name, _ in STAGES} - {"cli"}
"""Every stage but the command line, whose subcommands import what they run only when they run (docs/design.md
section 6)."""


def _modules() -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package), for every source file."""
    out = {}
    for package, folder in SOURCES.items():
        for f in sorted(folder.rglob("*.py")):
            parts = f.relative_to(folder).with_suffix("").parts
            is_pkg = parts[-1] == "__init__"
            out[".".join((package, *(parts[:-1] if is_pkg else parts)))] = (f, is_pkg)
    return out


MODULES = _modules()


def _ancestors(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def _imports(name: str, path: Path, is_pkg: bool):
    """``(target, lineno, in_function)`` for each package module the file imports.

    ``from P import a``: the submodule ``P.a`` where it is one, and ``P`` itself where a
    name of its ``__init__`` is imported or ``P`` is not a package this module lies in
    (its ``__init__`` runs first).  Packages the module lies in are initialised before it
    in any case, so an edge to them is no dependency.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = _ancestors(name)
    functions = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    inside = {id(n) for f in functions for n in ast.walk(f) if n is not f}
    typing_only = {id(n) for b in ast.walk(tree) if isinstance(b, ast.If) and ast.unparse(b.test) in
                   ("TYPE_CHECKING", "typing.TYPE_CHECKING") for s in b.body for n in ast.walk(s)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                pkg = ".".join(base + ([node.module] if node.module else []))
            else:
                pkg = node.module
            subs = [f"{pkg}.{a.name}" for a in node.names if f"{pkg}.{a.name}" in MODULES]
            targets = subs + ([pkg] if len(subs) < len(node.names) or pkg not in here else [])
        else:
            continue
        for t in targets:
            while t and t not in MODULES:  # import a.b.c of a name: the deepest module
                t = t.rpartition(".")[0]
            if t and t != name and t not in here:
                yield t, node.lineno, id(node) in inside


GRAPH: dict[str, set[str]] = defaultdict(set)
FUNCTION_IMPORTS: list[tuple[str, int]] = []
for _name, (_path, _is_pkg) in MODULES.items():
    GRAPH[_name]
    for _t, _line, _inner in _imports(_name, _path, _is_pkg):
        GRAPH[_name].add(_t)
        if _inner:
            FUNCTION_IMPORTS.append((_name, _line))


def stage(name: str) -> int:
    """The stage index of a module (its top-level part under svbrdf_tool; ``export`` for models/export)."""
    part = name.split(".")[1] if "." in name else ""
    return STAGE_OF[part]


def cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_is_read():
    # the reader itself: a few imports every version of the code has (a reader that found none would pass everything)
    assert "svbrdf_tool.physics.ggx" in GRAPH["svbrdf_tool.physics.lumitexel"]
    assert "svbrdf_tool.physics" in GRAPH["svbrdf_tool.fitting.fit"]
    assert "svbrdf_tool.fitting.pool" in GRAPH["svbrdf_tool.fitting.fit"]  # from . import pool
    assert sum(len(v) for v in GRAPH.values()) > 300
    assert "svbrdf_tool.svbrdf" not in GRAPH["svbrdf_tool.compare"]  # its import under TYPE_CHECKING is no edge


def test_cycles_are_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_every_module_has_a_stage():
    missing = sorted({n for n in MODULES if (n.split(".")[1] if "." in n else "") not in STAGE_OF})
    assert not missing, f"modules in no stage of STAGES (add them where docs/design.md section 6 puts them): {missing}"


def test_no_import_cycles():
    found = cycles(GRAPH)
    assert not found, "import cycles (imports inside functions count):\n" + "\n".join(" <-> ".join(c) for c in found)


def test_no_stage_imports_a_later_stage():
    bad = sorted(
        f"{a} ({STAGES[stage(a)][0]}) imports {b} ({STAGES[stage(b)][0]})"
        for a, targets in GRAPH.items() for b in targets if stage(b) > stage(a)
    )
    assert not bad, "a stage imports a later one (docs/design.md section 6):\n" + "\n".join(bad)


def _uncommented_function_imports(path: Path) -> list[int]:
    """Lines of the imports inside functions of ``path`` with no comment on their line or the line above."""
    with open(path, "rb") as f:
        comments = {tok.start[0] for tok in tokenize.tokenize(f.readline) if tok.type == tokenize.COMMENT}
    tree = ast.parse(path.read_text(encoding="utf-8"))
    lines = set()
    for f in [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]:
        for node in ast.walk(f):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and not ({node.lineno, node.lineno - 1} & comments):
                lines.add(node.lineno)
    return sorted(lines)


@pytest.mark.parametrize("stage_name", sorted(COMMENTED_STAGES))
def test_imports_inside_functions_say_why(stage_name):
    paths = [MODULES[n][0] for n in MODULES if STAGES[stage(n)][0] == stage_name]
    assert paths
    bad = [f"{p.relative_to(ROOT)}:{line}" for p in paths for line in _uncommented_function_imports(p)]
    assert not bad, "imports inside functions without a comment saying why (torch, Ray, an optional library):\n" + "\n".join(bad)


def test_an_uncommented_function_import_is_found(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os\n\n\ndef f():\n    import json\n\n\ndef g():\n    # torch is optional\n    import torch\n\n\n"
                   "def h():\n    import onnxruntime  # optional\n")
    assert _uncommented_function_imports(src) == [5]
