"""The layout rules of docs/architecture.md, checked: no import circle, files readable in one sitting,
filter kinds and scenarios named in one registry."""

import ast
import importlib
import pathlib

import pytest

import rta_service as rta

PKG = pathlib.Path(rta.__file__).parent
ROOT = PKG.parent
MAX_LINES = 500
LONG_REASON = "Why one file over 500 lines:"


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: pathlib.Path) -> set[str]:
    """The package's modules ``name`` imports, at module level or inside functions (a lazy import is a
    dependency too)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                chunks = package.split(".")
                chunks = chunks[: len(chunks) - (node.level - 1)]
                base = ".".join(chunks + ([node.module] if node.module else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                found.add(sub if sub in MODULES else base)
    return {m for m in found if m in MODULES and m != name}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_circle():
    graph = {name: _imports(name, path) for name, path in MODULES.items()}
    assert graph["rta_service.filters.asif"] >= {"rta_service.filters.base", "rta_service.filters.records"}
    assert _cycles(graph) == []


def test_the_cycle_check_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_modules_fit_in_one_sitting():
    long = {}
    for name, path in MODULES.items():
        lines = len(path.read_text().splitlines())
        doc = ast.get_docstring(ast.parse(path.read_text())) or ""
        if lines > MAX_LINES and LONG_REASON not in doc:
            long[name] = lines
    assert long == {}, f"over {MAX_LINES} lines without '{LONG_REASON}' in the module docstring"


def _name_collections(tree) -> list[list[str]]:
    return [[e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            for node in ast.walk(tree) if isinstance(node, (ast.Tuple, ast.List, ast.Set))]


@pytest.mark.parametrize("what", ["filter kinds", "scenarios"])
def test_kinds_and_scenarios_are_listed_only_in_the_registry(what):
    names = set(rta.filter_kinds() if what == "filter kinds" else rta.scenario_names())
    offenders = []
    for name, path in MODULES.items():
        if name == "rta_service.registry":
            continue
        for strings in _name_collections(ast.parse(path.read_text())):
            if len(names & set(strings)) >= 2:
                offenders.append((name, sorted(names & set(strings))))
    assert offenders == [], f"{what} listed outside rta_service/registry.py"


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_imports(name):
    importlib.import_module(name)
