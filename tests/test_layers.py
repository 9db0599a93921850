"""The import graph of jaxlos/ and tuning/ has no cycles, and the speed devices are a leaf.

Built from the source with ``ast``: every import counts, the ones inside functions too
(an import deferred into a function still ties the two modules together). Relative
imports are resolved; the source folder tuning/ is the installed package jaxlos.tuning.
"""

import ast
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent
_TREES = {"jaxlos": _ROOT / "jaxlos", "jaxlos.tuning": _ROOT / "tuning"}
# The speed devices: a numeric or compiler trick lives here behind a named function, and
# imports nothing of jaxlos outside itself, so the physics never depends on a device.
_LEAF = ("jaxlos._fast", "jaxlos._fast_cpu")


def _modules():
    """{module name: (path, is_package)} for every .py file under the two trees."""
    out = {}
    for prefix, folder in _TREES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            package = parts[-1] == "__init__"
            if package:
                parts = parts[:-1]
            out[".".join((prefix, *parts))] = (path, package)
    return out


def _graph():
    """{module: {modules it imports}}, restricted to the two trees. ``from x import y``
    counts as an import of x.y when x.y is a module, else of x."""
    mods = _modules()
    graph = {}
    for name, (path, package) in mods.items():
        here = name if package else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    base = ".".join(base + ([node.module] if node.module else []))
                else:
                    base = node.module
                # `from x import y` imports the module x.y when there is one, else x
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names
                ]
            else:
                continue
            for t in targets:
                # `import jaxlos.x.y` imports jaxlos.x.y (and runs its packages' inits,
                # which are not edges of the importing module's design)
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    edges.add(t)
        graph[name] = edges
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _in_leaf(name):
    return any(name == p or name.startswith(p + ".") for p in _LEAF)


def test_graph_sees_the_trees():
    graph = _graph()
    # the test would pass vacuously on an empty or mis-resolved graph
    assert "jaxlos._loop" in graph and "jaxlos.tuning._train" in graph
    assert "jaxlos._params" in graph["jaxlos._config"]
    assert any(m.startswith("jaxlos.") for m in graph["jaxlos.tuning._train"])


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles (function-level imports included):\n" + "\n".join(
        " <-> ".join(c) for c in cycles
    )


def test_speed_devices_are_a_leaf():
    graph = _graph()
    bad = {
        m: sorted(t for t in graph[m] if not _in_leaf(t))
        for m in graph
        if _in_leaf(m) and any(not _in_leaf(t) for t in graph[m])
    }
    assert not bad, f"speed devices import jaxlos outside themselves: {bad}"
