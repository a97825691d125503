"""The onboard runtime never imports the ground side (docs/design.md, "Layout and the direction of imports"):
every module of flightpose/ but cli.py (the top floor, which dispatches lazily) is parsed, and no
import of torch, export, sim_link or the renderer (mitsuba, drjit) may appear anywhere in it,
function-local imports included."""

import ast
from pathlib import Path

import pytest

RUNTIME = Path(__file__).resolve().parents[1] / "flightpose"
FORBIDDEN = ("torch", "export", "sim_link", "mitsuba", "drjit")


def imported_roots(tree: ast.AST) -> set[str]:
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
            "import_module",
            "__import__",
        ):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                roots.add(node.args[0].value.split(".")[0])
    return roots


MODULES = sorted(p for p in RUNTIME.rglob("*.py") if p.relative_to(RUNTIME).as_posix() != "cli.py")


def test_every_runtime_module_is_checked():
    assert len(MODULES) >= 19 and RUNTIME / "estimate" / "pipeline.py" in MODULES, [p.name for p in MODULES]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(RUNTIME).as_posix())
def test_runtime_module_imports_no_ground_side(path):
    bad = imported_roots(ast.parse(path.read_text(), str(path))) & set(FORBIDDEN)
    assert not bad, f"{path.relative_to(RUNTIME)} imports {sorted(bad)}"


def test_the_checker_sees_function_local_and_dynamic_imports():
    code = "def f():\n    import torch.nn\n    from sim_link import x\n    importlib.import_module('export.train')\n"
    assert imported_roots(ast.parse(code)) >= {"torch", "sim_link", "export"}


def test_the_dictionary_is_a_leaf_the_service_imports():
    """flightpose/wire/telemetry.py (events, counters, stages) imports no module of flightpose, so the service
    imports it without a circle; docs/protocol.md is written above both (flightpose/wire/protocol_doc.py)."""
    tree = ast.parse((RUNTIME / "wire" / "telemetry.py").read_text())
    modules = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    modules |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not {m for m in modules if m.split(".")[0] == "flightpose"}, sorted(modules)
    service = ast.parse((RUNTIME / "service" / "service.py").read_text())
    assert "flightpose.wire.protocol_doc" not in {
        n.module for n in ast.walk(service) if isinstance(n, ast.ImportFrom) and n.module
    }
