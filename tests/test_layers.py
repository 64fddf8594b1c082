"""The package's floors (docs/design.md, "Where code goes"): no import circle (imports inside functions count too),
no import from a higher floor, the config package on the ground, no module longer than 400 lines and no function
longer than 80."""

import ast
import re

from conftest import ROOT

PACKAGE = ROOT / "cocktail"
MAX_LINES = 400
MAX_FUNCTION_LINES = 80
LONG_FUNCTIONS: set[str] = set()  # functions allowed over the cap: none


def module_name(path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def floors() -> dict[str, int]:
    """Module -> floor, from docs/design.md's table: a file names its module, a folder every module in it (a file
    named on its own row wins over its folder's row)."""
    by_file, by_folder = {}, {}
    for line in (ROOT / "docs" / "design.md").read_text().splitlines():
        row = re.match(r"\| (\d) [^|]*\| ([^|]*) \|", line)
        if row:
            for path in re.findall(r"`(cocktail/[\w/.]*)`", row.group(2)):
                target = by_folder if path.endswith("/") else by_file
                target[path] = int(row.group(1))
    out = {}
    for name, path in MODULES.items():
        rel = str(path.relative_to(ROOT))
        folders = [f for f in by_folder if rel.startswith(f)]
        if rel in by_file:
            out[name] = by_file[rel]
        elif folders:
            out[name] = by_folder[max(folders, key=len)]
    return out


def imports(name: str) -> set[str]:
    """The cocktail modules ``name`` imports anywhere in its file, at module level or inside functions."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    return {dep for dep in imported_modules(path.read_text(), package) if dep != name}


def imported_modules(source: str, package: str) -> set[str]:
    """The cocktail modules a source imports (every ``import`` node, wherever it stands), relative ones resolved
    against ``package``."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importing package
                parent = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(parent + ([base] if base else []))
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names}
    deps = set()
    for dep in found:
        while dep not in MODULES and "." in dep:  # an attribute of a module: the module
            dep = dep.rpartition(".")[0]
        if dep in MODULES:
            deps.add(dep)
    return deps


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_circle_finder_finds_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_imports_inside_functions_and_relative_ones_count():
    source = "def f():\n    from cocktail.config import ZOO\n    from .bounds import crown\n    import cocktail.io\n"
    assert imported_modules(source, "cocktail.verify") == {"cocktail.config", "cocktail.verify.bounds", "cocktail.io"}


def test_no_import_circle():
    graph = {name: imports(name) for name in MODULES}
    assert circles(graph) == []


def test_config_is_the_ground_floor():
    schema = [name for name in MODULES if name == "cocktail.config" or name.startswith("cocktail.config.")]
    assert len(schema) > 1
    assert {name: {d for d in imports(name) if not d.startswith("cocktail.config")} for name in schema} == {
        name: set() for name in schema}


def test_no_module_is_longer_than_the_limit():
    long = {name: n for name, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_no_function_is_longer_than_the_limit():
    long = {f"{name}.{node.name}": node.end_lineno - node.lineno + 1 for name, p in MODULES.items()
            for node in ast.walk(ast.parse(p.read_text())) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES}
    assert set(long) == LONG_FUNCTIONS, long


def test_every_module_has_a_floor_and_imports_only_downwards():
    floor = floors()
    assert sorted(set(MODULES) - set(floor)) == []  # docs/design.md places every module
    upward = {f"{name} (floor {floor[name]}) -> {dep} (floor {floor[dep]})"
              for name in MODULES for dep in imports(name) if floor[dep] > floor[name]}
    assert sorted(upward) == []
