"""The package's layering: every module imports, nothing imports upward, no import cycles.

Layers, lowest first (a module may import its own layer's package and any lower layer):

    errors, files, config, checkpoint   <- geometry <- scenario <- sim
        <- {risk, plausibility, metrics} <- sources <- models <- planners <- edits
        <- record <- env <- suite <- analysis <- search <- evaluation <- report
        <- {jobs, testing} <- cli

Imports are read from the source (module level and inside functions alike), so a lazy import
that hides a cycle or an upward dependency is caught too.
"""

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

import marl_edit

LAYERS = (
    ("errors", "files", "config", "checkpoint"),
    ("geometry",),
    ("scenario",),
    ("sim",),
    ("risk", "plausibility", "metrics"),
    ("sources",),
    ("models",),
    ("planners",),
    ("edits",),
    ("record",),
    ("env",),
    ("suite",),
    ("analysis",),
    ("search",),
    ("evaluation",),
    ("training",),
    ("report",),
    ("jobs", "testing"),
    ("cli",),
)
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}
ROOT = Path(marl_edit.__file__).parent


def _modules() -> list[str]:
    return sorted(
        m.name
        for m in pkgutil.walk_packages(marl_edit.__path__, "marl_edit.")
        if "__main__" not in m.name
    )


def _file(module: str) -> Path:
    rel = Path(*module.split(".")[1:])
    pkg = ROOT / rel / "__init__.py"
    return pkg if pkg.exists() else ROOT / rel.with_suffix(".py")


def _resolve(name: str) -> str:
    """The module an import of ``name`` loads last: a submodule if one exists, else the package."""
    parts = name.split(".")
    while len(parts) > 1:
        cand = ".".join(parts)
        rel = Path(*parts[1:])
        if (ROOT / rel / "__init__.py").exists() or (ROOT / rel.with_suffix(".py")).exists():
            return cand
        parts = parts[:-1]
    return "marl_edit"


def _imports(module: str) -> set[str]:
    tree = ast.parse(_file(module).read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {_resolve(a.name) for a in node.names if a.name.startswith("marl_edit")}
        elif (
            isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("marl_edit")
        ):
            for a in node.names:
                out.add(_resolve(f"{node.module}.{a.name}"))
    out.discard(module)
    return out


def _top(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


MODULES = _modules()


@pytest.mark.parametrize("module", MODULES)
def test_every_module_imports(module):
    importlib.import_module(module)


def test_every_top_level_module_has_a_layer():
    tops = {_top(m) for m in MODULES} - {None}
    assert tops <= set(LAYER), f"modules without a layer: {sorted(tops - set(LAYER))}"


def test_no_upward_or_sideways_import():
    bad = []
    for m in MODULES:
        top = _top(m)
        if top is None:
            continue
        for dep in _imports(m):
            dtop = _top(dep)
            if dtop is None or dtop == top:
                continue
            if LAYER[dtop] > LAYER[top] or (LAYER[dtop] == LAYER[top] and LAYER[top] != 0):
                bad.append(f"{m} -> {dep}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_no_import_cycles():
    graph = {m: _imports(m) & set(MODULES) for m in MODULES}
    # Tarjan's strongly connected components
    index, low, stack, on, sccs, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                sccs.append(sorted(comp))

    for v in MODULES:
        if v not in index:
            visit(v)
    assert not sccs, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in sccs)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The rules above are not vacuous: the resolver finds real edges of known modules."""
    assert "marl_edit.geometry.lanes" in _imports("marl_edit.sim.engine")
    assert "marl_edit.scenario" in _imports("marl_edit.sim.engine") or (
        "marl_edit.scenario.scenario" in _imports("marl_edit.sim.engine")
    )
    assert LAYER["sim"] > LAYER["scenario"] > LAYER["geometry"]
