"""The layout's rules, checked on the source: the import-linter contract in pyproject.toml (layers:
commands over gateway and replay over streaming and recording over drivers and the planner over the
profile and errors), no import cycle anywhere (imports inside functions included), and the size rules
(modules under 500 lines, functions under 80) outside tests/ and tools/."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("vsgate", "drivers")


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def test_the_import_linter_contract_holds():
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(lint)], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    contracts = (ROOT / "pyproject.toml").read_text().count("[[tool.importlinter.contracts]]")
    assert contracts >= 1 and f"{contracts} kept, 0 broken" in proc.stdout


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative: the components with more than one module (the import cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
    return cycles


def _module_graph() -> dict[str, set[str]]:
    sys.path.insert(0, str(ROOT))
    graph = grimp.build_graph(*PACKAGES, exclude_type_checking_imports=True)  # not imported at run time
    # a package's __init__ is where its submodules' parent lives, not a user of them: leave parents out
    return {m: {i for i in graph.find_modules_directly_imported_by(m) if not m.startswith(i + ".")}
            for m in graph.modules}


def test_no_import_cycle_between_modules():
    assert _strongly_connected(_module_graph()) == []


def _modules_on_disk(packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted name -> file of every module under the given top-level folders (namespace packages too)."""
    out = {}
    for pkg in packages:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imported(name: str, modules: dict[str, Path]) -> str | None:
    """The module of ``name`` (a module, or an object in one): its longest prefix that is a module."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _every_import_graph(packages: tuple[str, ...]) -> dict[str, set[str]]:
    """Module -> the modules it imports, read with ast: every import, at module level, in functions and
    under ``if TYPE_CHECKING`` alike (a type-only circle is still a circle for a reader)."""
    modules = _modules_on_disk(packages)
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {_imported(a.name, modules) for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets |= {_imported(f"{base}.{a.name}", modules) for a in node.names}
        # a package's __init__ is where its submodules' parent lives, not a user of them: leave parents out
        graph[module] = {t for t in targets if t and t != module and not module.startswith(t + ".")}
    return graph


def test_no_import_cycle_in_vsgate_drivers_and_tools_counting_type_only_and_function_imports():
    cycles = _strongly_connected(_every_import_graph(("vsgate", "drivers", "tools")))
    assert cycles == [], "import cycles (modules that import each other, also through others): " + repr(cycles)


def test_the_ast_import_graph_sees_function_and_type_checking_imports():
    graph = _every_import_graph(("tools",))
    assert "tools.bench_copp" in graph["tools.bench_third_order"]  # a module-level import, for reference
    graph = _every_import_graph(("drivers",))
    assert "drivers.sim.link" in graph["drivers.sim.supervision"]


def test_the_cycle_finder_finds_a_cycle():
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _sources() -> list[Path]:
    return [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]


def test_modules_are_under_500_lines_and_functions_under_80():
    long_modules, long_functions = [], []
    for path in _sources():
        text = path.read_text()
        if text.count("\n") > 500:
            long_modules.append(f"{path.relative_to(ROOT)} ({text.count(chr(10))} lines)")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > 80:
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length} lines)")
    assert long_modules == [] and long_functions == []


# --- package size rule (issue #20 item 5; written by restructure.py) ---
MAX_MODULES_PER_PACKAGE = 15


def test_no_package_folder_of_vsgate_holds_over_15_modules():
    """Every package folder of vsgate/ holds at most 15 modules, its __init__.py counted: a reader finds a
    module by its package's role (as toppra's constraint/, algorithm/, solverwrapper/)."""
    crowded = {}
    for folder in sorted({p.parent for p in (ROOT / "vsgate").rglob("__init__.py")}):
        count = len(list(folder.glob("*.py")))
        if count > MAX_MODULES_PER_PACKAGE:
            crowded[str(folder.relative_to(ROOT))] = count
    assert crowded == {}, f"package folders over {MAX_MODULES_PER_PACKAGE} modules: {crowded}"
