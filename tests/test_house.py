"""The house rules of the package (issue 19): small modules, short functions, one definition per name,
no import that runs upward."""

import ast
from collections import defaultdict
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "colmap_hartley"
MODULES = sorted(PACKAGE.rglob("*.py"))


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"))


def test_no_module_over_500_lines():
    long = {str(p.relative_to(PACKAGE)): n for p in MODULES if (n := len(p.read_text().splitlines())) > 500}
    assert not long, long


def test_no_function_over_80_lines():
    long = [f"{p.relative_to(PACKAGE)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1})"
            for p in MODULES for node in ast.walk(_tree(p))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno >= 80]
    assert not long, long


def test_one_definition_per_public_name():
    where = defaultdict(list)
    for p in MODULES:
        for node in _tree(p).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
                where[node.name].append(str(p.relative_to(PACKAGE)))
    assert not {n: w for n, w in where.items() if len(w) > 1}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("colmap_hartley"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("colmap_hartley"))
    return out


def test_the_solver_and_calibration_stay_below_colmap():
    allowed = {"solver": ("colmap_hartley.solver", "colmap_hartley.validation", "colmap_hartley.statuses"),
               "calibrate": ("colmap_hartley.solver", "colmap_hartley.calibrate", "colmap_hartley.colmap.conventions",
                             "colmap_hartley.validation", "colmap_hartley.statuses", "colmap_hartley.parallel",
                             "colmap_hartley.colmap.database")}
    bad = []
    for sub, ok in allowed.items():
        for p in (PACKAGE / sub).rglob("*.py"):
            for name in _imports(p):
                if name != "colmap_hartley" and not name.startswith(ok):
                    bad.append(f"{p.relative_to(PACKAGE)} imports {name}")
    assert not bad, bad
    for p in (PACKAGE / "solver").rglob("*.py"):
        modules = {a.name for node in ast.walk(_tree(p)) if isinstance(node, ast.Import) for a in node.names}
        modules |= {node.module for node in ast.walk(_tree(p)) if isinstance(node, ast.ImportFrom)}
        assert "pycolmap" not in modules, p
