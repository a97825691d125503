"""The runtime's imports are a layering (docs/design.md, "Layout and the direction of imports").

Every module of flightpose/ is parsed with ``ast``; an arrow runs from a module to every flightpose module it
imports anywhere in it: at module level, inside a function, under ``TYPE_CHECKING``, or by
``importlib.import_module(...)`` / ``__import__(...)`` with a constant name. Checked:

- the onboard runtime never imports the ground side: no torch, export, sim_link or the renderer (mitsuba, drjit)
  in any module but cli.py (the top floor, which dispatches lazily and may import anything);
- no import circle among its modules, nor among its sub-packages (core, wire, estimate, …: package A → B when
  any module of A imports any module of B);
- no re-export façade: no module-level ``__getattr__``, no imported name in an ``__all__``, and every name
  imported from a flightpose module is imported from the module that defines it;
- a wire client (protocol, housekeeping, codec, pose, telemetry) loads neither OpenCV nor ONNX Runtime nor the estimator.
"""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ROOT / "flightpose"
FORBIDDEN = ("torch", "export", "sim_link", "mitsuba", "drjit")
TOP_FLOOR = "flightpose.cli"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


SOURCES = {module_name(p): p for p in sorted(RUNTIME.rglob("*.py"))}
TREES = {name: ast.parse(path.read_text(), str(path)) for name, path in SOURCES.items()}
MODULES = sorted(p for p in SOURCES.values() if module_name(p) != TOP_FLOOR)


def _is_dynamic_import(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.Call)
        and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__")
        and bool(node.args)
        and isinstance(node.args[0], ast.Constant)
        and isinstance(node.args[0].value, str)
    )


def imported_roots(tree: ast.AST) -> set[str]:
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
        elif _is_dynamic_import(node):
            roots.add(node.args[0].value.split(".")[0])
    return roots


def imported_modules(name: str, tree: ast.AST, is_package: bool = False) -> dict[str, int]:
    """Every module name ``name``'s code imports, with the line of its first import: ``import a.b``,
    ``from a import b`` (a.b too, in case b is a module), relative forms resolved, and dynamic imports."""
    package = name if is_package else name.rpartition(".")[0]
    found: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        elif _is_dynamic_import(node):
            targets = [node.args[0].value]
        else:
            continue
        for target in targets:
            found.setdefault(target, node.lineno)
    return found


def arrows(sources: dict[str, ast.AST], packages: set[str]) -> dict[str, dict[str, int]]:
    """module → {module it imports (the named one and the packages above it): line}, among ``sources``."""
    graph: dict[str, dict[str, int]] = {name: {} for name in sources}
    for name, tree in sources.items():
        for target, line in imported_modules(name, tree, name in packages).items():
            parts = target.split(".")
            for i in range(len(parts), 0, -1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
                above = ".".join(parts[:i])
                if above in sources and above != name:
                    graph[name].setdefault(above, line)
    return graph


def circles(graph: dict[str, set[str]] | dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def subpackage(module: str) -> str | None:
    """``flightpose.wire.codec`` → ``wire``; the top-level modules (``flightpose``, cli.py) are in none."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and (RUNTIME / parts[1]).is_dir() else None


PACKAGES = {module_name(p) for p in SOURCES.values() if p.name == "__init__.py"}
GRAPH = arrows({name: tree for name, tree in TREES.items() if name != TOP_FLOOR}, PACKAGES)


def _tied_by(graph: dict[str, dict[str, int]], component: list[str]) -> list[str]:
    return [
        f"{SOURCES[a].relative_to(ROOT)}:{line} imports {b}"
        for a in component
        for b, line in sorted(graph[a].items())
        if b in component
    ]


def test_every_runtime_module_is_checked():
    assert len(MODULES) >= 19 and RUNTIME / "estimate" / "pipeline.py" in MODULES, [p.name for p in MODULES]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(RUNTIME).as_posix())
def test_runtime_module_imports_no_ground_side(path):
    bad = imported_roots(TREES[module_name(path)]) & set(FORBIDDEN)
    assert not bad, f"{path.relative_to(RUNTIME)} imports {sorted(bad)}"


def test_the_checker_sees_function_local_and_dynamic_imports():
    code = "def f():\n    import torch.nn\n    from sim_link import x\n    importlib.import_module('export.train')\n"
    assert imported_roots(ast.parse(code)) >= {"torch", "sim_link", "export"}


def test_no_import_circle_among_the_runtime_modules():
    found = circles(GRAPH)
    assert not found, "\n".join(f"circle {c}:\n  " + "\n  ".join(_tied_by(GRAPH, c)) for c in found)


def test_no_import_circle_among_the_runtime_subpackages():
    packages: dict[str, set[str]] = {}
    ties: dict[tuple[str, str], str] = {}
    for a, targets in GRAPH.items():
        for b, line in sorted(targets.items(), key=lambda t: -len(t[0])):  # the module, then its package
            pa, pb = subpackage(a), subpackage(b)
            if pa is None or pb is None:
                continue
            packages.setdefault(pa, set())
            packages.setdefault(pb, set())
            if pa != pb:
                packages[pa].add(pb)
                ties.setdefault((pa, pb), f"{SOURCES[a].relative_to(ROOT)}:{line} imports {b}")
    # core, wire, estimate, refine, track, loop, service, measure, bop
    assert len(packages) >= 9, sorted(packages)
    found = circles(packages)
    assert not found, "\n".join(
        f"circle {c}: " + "; ".join(ties[(a, b)] for a in c for b in sorted(packages[a]) if b in c)
        for c in found
    )


def test_the_checker_finds_a_circle_through_a_function_level_or_dynamic_import():
    sources = {
        "pkg": ast.parse(""),
        "pkg.a": ast.parse("from pkg.b import x\n"),
        "pkg.b": ast.parse("def f():\n    from pkg import a\n"),
        "pkg.c": ast.parse("import importlib\nM = importlib.import_module('pkg.d')\n"),
        "pkg.d": ast.parse("from . import c\n"),
        "pkg.e": ast.parse("import pkg.a\n"),
    }
    assert circles(arrows(sources, {"pkg"})) == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.d"]]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(RUNTIME).as_posix())
def test_no_module_level_getattr(path):
    tree = TREES[module_name(path)]
    defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)}
    defined |= {
        t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)
    }
    assert "__getattr__" not in defined, (
        f"{path.relative_to(ROOT)}: a module-level __getattr__ (import the name)"
    )


def module_imports(tree: ast.Module) -> dict[str, tuple[str, str]]:
    """The names a module binds by a module-level ``from flightpose… import`` (TYPE_CHECKING blocks too):
    bound name → (module, name there)."""
    bound = {}
    for node in tree.body:
        for stmt in node.body if isinstance(node, ast.If) else [node]:
            if (
                isinstance(stmt, ast.ImportFrom)
                and stmt.level == 0
                and (stmt.module or "").startswith("flightpose")
            ):
                bound |= {alias.asname or alias.name: (stmt.module, alias.name) for alias in stmt.names}
    return bound


IMPORTED = {name: module_imports(tree) for name, tree in TREES.items()}


def borrowed_names(tree: ast.AST) -> list[tuple[int, str, str]]:
    """(line, name, module) for each flightpose name this code takes from a module that only imports it:
    ``from M import n`` and ``M_alias.n``."""
    aliases, found = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in IMPORTED:
            for alias in node.names:
                if f"{node.module}.{alias.name}" in SOURCES:
                    aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
                elif alias.name in IMPORTED[node.module]:
                    found.append((node.lineno, alias.name, node.module))
        elif isinstance(node, ast.Import):
            aliases |= {a.asname: a.name for a in node.names if a.asname and a.name in SOURCES}
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
            module = aliases[node.value.id]
            if node.attr in IMPORTED[module]:
                found.append((node.lineno, node.attr, module))
    return found


@pytest.mark.parametrize("path", sorted(SOURCES.values()), ids=lambda p: p.relative_to(RUNTIME).as_posix())
def test_no_reexport_facade(path):
    """A module exports what it defines; its users import every name from that module, not through another."""
    name = module_name(path)
    tree = TREES[name]
    exported = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
            exported = {e.value for e in node.value.elts if isinstance(e, ast.Constant)}
    assert not exported & set(IMPORTED[name]), f"{path.relative_to(ROOT)}: __all__ lists imported names"
    borrowed = [
        f"{path.relative_to(ROOT)}:{line}: {n} through {m}; its home is {IMPORTED[m][n][0]}"
        for line, n, m in borrowed_names(tree)
    ]
    assert not borrowed, "\n".join(borrowed)


WIRE_CLIENTS = (
    "flightpose.wire.protocol",
    "flightpose.wire.housekeeping",
    "flightpose.wire.codec",
    "flightpose.wire.pose",
    "flightpose.wire.telemetry",
)
HEAVY = ("cv2", "onnxruntime")
NOT_FOR_A_CLIENT = ("estimate", "refine", "track", "loop", "service", "measure", "bop")


@pytest.mark.parametrize("module", WIRE_CLIENTS)
def test_a_wire_client_loads_no_opencv_onnxruntime_or_estimator(module):
    """What a camera or a ground station imports to talk to the service (a fresh interpreter: this one has
    loaded everything by now)."""
    code = f"import json, sys\nimport {module}\nprint(json.dumps(sorted(sys.modules)))"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=60
    )
    assert done.returncode == 0, done.stderr
    loaded = set(json.loads(done.stdout))
    assert module in loaded  # the probe ran
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))
    runtime = {m for m in loaded if m.startswith("flightpose.") and subpackage(m) in NOT_FOR_A_CLIENT}
    assert not runtime, sorted(runtime)


def test_the_dictionary_is_a_leaf_the_service_imports():
    """flightpose/wire/telemetry.py (events, counters, stages) imports no module of flightpose, so the service
    imports it without a circle; docs/protocol.md is written above both (flightpose/service/protocol_doc.py)."""
    assert not GRAPH["flightpose.wire.telemetry"], GRAPH["flightpose.wire.telemetry"]
    assert "flightpose.service.protocol_doc" not in GRAPH["flightpose.service.service"]
    assert "flightpose.service.protocol_doc" not in GRAPH["flightpose.service.config"]
    assert "flightpose.service.config" in GRAPH["flightpose.service.protocol_doc"]
