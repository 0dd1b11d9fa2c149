"""The import graph of ``src/tdflow`` (read with the stdlib ``ast``, nothing imported) has no cycle, and
function-local imports are only for optional dependencies and start-up cost, each saying so in a comment.

A function-local import is allowed when the import line, or a comment line right above it, says
``optional dependency`` or ``start-up cost`` (a heavy library that only some commands need). There is no other
function-local import (``UNCOMMENTED_CEILING`` is 0): an import that would close a cycle is a sign that the
shared piece belongs in a lower module (as ``envs/names.py``, ``envs/spec.py``, ``data/loaded.py`` and
``data/results.py`` are).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"
PKG = SRC / "tdflow"
REASONS = ("optional dependency", "start-up cost")
UNCOMMENTED_CEILING = 0


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {module_name(p): p for p in PKG.rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def module_level_imports(tree: ast.Module) -> Iterator[ast.Import | ast.ImportFrom]:
    """Imports that run when the module is imported: outside functions and ``if TYPE_CHECKING:`` blocks."""
    stack: list[ast.AST] = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        elif isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
        else:
            stack.extend(ast.iter_child_nodes(node))


def targets(node: ast.Import | ast.ImportFrom, current: str, is_pkg: bool) -> set[str]:
    """The tdflow modules an import statement executes (``from a import b``: ``a.b`` when it is a module)."""
    out: set[str] = set()
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            anchor = current.split(".") if is_pkg else current.split(".")[:-1]
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join([*anchor, base] if base else anchor)
        subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in MODULES]
        # ``from pkg import sub`` of submodules only needs ``pkg`` started, not finished: no edge to ``pkg``
        names = subs if len(subs) == len(node.names) else [base, *subs]
    for n in names:
        while n and n not in MODULES:
            n = n.rpartition(".")[0]
        if n.startswith("tdflow") and n in MODULES:
            out.add(n)
    return out


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges: set[str] = set()
        for node in module_level_imports(tree):
            edges |= targets(node, name, path.name == "__init__.py")
        graph[name] = edges - {name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on: set[str] = set()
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
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def local_imports() -> list[tuple[str, int, str, bool]]:
    """Every import inside a function: (file, line, source line, whether a comment gives a reason)."""
    out = []
    for path in sorted(PKG.rglob("*.py")):
        text = path.read_text()
        lines = text.splitlines()
        seen: set[int] = set()
        for fn in ast.walk(ast.parse(text)):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)) and node.lineno not in seen:
                    seen.add(node.lineno)
                    here = lines[node.lineno - 1]
                    above = lines[node.lineno - 2].strip() if node.lineno > 1 else ""
                    said = any(r in here for r in REASONS) or (above.startswith("#") and any(r in above for r in REASONS))
                    out.append((str(path.relative_to(PKG)), node.lineno, here.strip(), said))
    return out


def test_the_graph_sees_the_package() -> None:
    graph = import_graph()
    assert "tdflow.runs.store" in graph and "tdflow.runs.cache" in graph["tdflow.runs.store"]
    assert "tdflow.experiments.rows" in graph["tdflow.experiments.runner"]


def test_no_import_cycles() -> None:
    found = cycles(import_graph())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_function_local_imports_say_why() -> None:
    found = local_imports()
    unexplained = [f"{f}:{n}: {src}" for f, n, src, said in found if not said]
    assert len(unexplained) <= UNCOMMENTED_CEILING, (
        f"{len(unexplained)} function-local imports without a reason (at most {UNCOMMENTED_CEILING}); move them "
        "to the top of the module, or say '# optional dependency' / '# start-up cost':\n" + "\n".join(unexplained))
