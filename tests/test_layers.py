"""The import graph: no cycles, the built-in estimators on the public API only, and no
import of the project's own modules hidden inside a function (the layering itself is the
import-linter contracts in pyproject.toml, which CI runs)."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
#: Where each import package's sources live (pyproject's package-dir).
PACKAGES = {"roacompare": ROOT / "roacompare", "roacompare.estimators": ROOT / "estimators"}
#: Function-level imports of the project's own modules that are allowed, and why.
LAZY = {
    # the experiment pipeline (pandas, the runner) loads with rc.run_experiment, not with the package
    ("roacompare", "roacompare.pipeline.api"),
    # the network and trainer import torch: the neural estimator's class loads without it
    ("roacompare.estimators.neural.estimator", "roacompare.estimators.neural.network"),
    ("roacompare.estimators.neural.estimator", "roacompare.estimators.neural.trainer"),
}


def _modules():
    out = {}
    for pkg, path in PACKAGES.items():
        for f in path.rglob("*.py"):
            parts = list(f.relative_to(path).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = f
    return out


def _is_type_checking(node):
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(name, path, modules):
    """(imported module, at module level?) for every import of a project module in ``path``."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    base = name if is_pkg else name.rpartition(".")[0]
    found = []

    def visit(node, top):
        for child in ast.iter_child_nodes(node):
            if _is_type_checking(child):
                continue
            nested = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.ImportFrom):
                if child.level:
                    anchor = base.split(".")
                    anchor = anchor[: len(anchor) - (child.level - 1)]
                    target = ".".join(anchor + ([child.module] if child.module else []))
                else:
                    target = child.module or ""
                for alias in child.names:
                    sub = f"{target}.{alias.name}"
                    hit = sub if sub in modules else target
                    if hit in modules:
                        found.append((hit, top))
            elif isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name in modules:
                        found.append((alias.name, top))
            visit(child, nested)

    visit(tree, True)
    return found


MODULES = _modules()
GRAPH = {m: _imports(m, p, MODULES) for m, p in MODULES.items()}


def _cycles(edges):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                strong(w)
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

    for v in edges:
        if v not in index:
            strong(v)
    return out


def _edges(graph):
    # a package's import of its own submodule (kinds/__init__ -> kinds.base) is how a
    # package is built, not a dependency of the submodule on the package
    return {m: {t for t, _ in deps if not t.startswith(m + ".")} for m, deps in graph.items()}


def test_the_graph_sees_the_whole_tree():
    assert {"roacompare.certify", "roacompare.pipeline.cli", "roacompare.estimators.sos",
            "roacompare.estimators.neural.trainer"} <= set(MODULES)  # fmt: skip
    assert ("roacompare.verify", True) in GRAPH["roacompare.certify"]


def test_no_import_cycles():
    assert _cycles(_edges(GRAPH)) == []


def test_a_cycle_is_found():
    # the check itself: a back-arrow from the closed loop to the certifier closes a circle
    graph = {m: list(d) for m, d in GRAPH.items()}
    graph["roacompare.closedloop"] = graph["roacompare.closedloop"] + [("roacompare.certify", False)]
    assert any("roacompare.closedloop" in c for c in _cycles(_edges(graph)))


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("roacompare.estimators")))
def test_estimators_import_only_the_public_api(module):
    allowed = {"roacompare", "roacompare.plugin"}
    bad = [t for t, _ in GRAPH[module] if t not in allowed and not t.startswith("roacompare.estimators")]
    assert bad == [], f"{module} imports framework internals {bad}; use roacompare.plugin"


def test_no_own_module_imported_inside_a_function():
    hidden = [(m, t) for m, deps in GRAPH.items() for t, top in deps if not top and (m, t) not in LAZY]
    assert hidden == []
