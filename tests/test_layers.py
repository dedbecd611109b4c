"""The layers of docs/ARCHITECTURE.md import only downwards, and only at module level (no import
inside a function to break a cycle), except the command line's lazy imports and optional
dependencies."""
from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

#: What each layer may import of hybridloc (itself always).
ALLOWED = {
    "base": set(),
    "lie": {"base"},
    "io": {"base", "lie"},
    "frontends": {"base", "lie", "io"},
    "backends": {"base", "lie", "io", "frontends"},
    "simulation": {"base", "lie", "io"},
    "evaluation": {"base", "lie", "io"},
    "app": {"base", "lie", "io", "frontends", "backends", "simulation", "evaluation"},
    "cli": {"base", "lie", "io", "frontends", "backends", "simulation", "evaluation", "app"},
}
BASE = {"errors", "defaults", "events", "extras"}
#: Modules a function may import lazily: optional or heavy dependencies of a feature.
#: The CNN frontend brings torch: a pose-only run does not load it.
LAZY_OK = {"tqdm", "numba", "torch", "matplotlib", "scipy", "evo", "ray", "rerun",
           "hybridloc.frontends.pf.engines.numba_kernels", "hybridloc.frontends.cnn.source",
           # they import OpenCV (the cnn extra): the core imports them where images are read
           "hybridloc.frontends.cnn.locator", "hybridloc.frontends.vo.mono",
           "hybridloc.frontends.vo.rgbd", "hybridloc.io.datasets"}


def layer_of_module(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "hybridloc" or len(parts) < 2:
        return None
    if parts[1] in BASE:
        return "base"
    return parts[1] if parts[1] in ALLOWED else None


def layer_of_file(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    if rel[0] in ("frontends", "backends"):
        return rel[0]
    if len(rel) == 2:                       # hybridloc/<module>.py
        return "base" if Path(rel[1]).stem in BASE else "app"
    return rel[1]


def sources() -> list[Path]:
    out = []
    for top in ("hybridloc", "frontends", "backends"):
        out += sorted((ROOT / top).rglob("*.py"))
    return out


def imports(tree: ast.AST) -> list[tuple[str, bool]]:
    """(module, inside a function) of every import in a module."""
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_func: bool) -> None:
        for child in ast.iter_child_nodes(node):
            f = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.ImportFrom) and child.module and child.level == 0:
                found.append((child.module, f))
            elif isinstance(child, ast.Import):
                found.extend((a.name, f) for a in child.names)
            visit(child, f)
    visit(tree, False)
    return found


def test_layers_import_only_downwards():
    bad = []
    for path in sources():
        if path.name == "__init__.py" and path.parent == ROOT / "hybridloc":
            continue                        # the package root re-exports lazily
        mine = layer_of_file(path)
        for mod, _ in imports(ast.parse(path.read_text())):
            other = layer_of_module(mod)
            if other is not None and other != mine and other not in ALLOWED[mine]:
                bad.append(f"{path.relative_to(ROOT)} ({mine}) imports {mod} ({other})")
    assert not bad, "\n".join(bad)


def test_no_function_level_imports_of_hybridloc_outside_the_cli():
    bad = []
    for path in sources():
        if layer_of_file(path) == "cli" or (path.name == "__init__.py" and
                                            path.parent == ROOT / "hybridloc"):
            continue
        for mod, in_func in imports(ast.parse(path.read_text())):
            if in_func and mod.startswith("hybridloc") and mod not in LAZY_OK:
                bad.append(f"{path.relative_to(ROOT)}: {mod}")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path):
    """The import walker finds a function-level import and an upward one (so the tests above
    can fail)."""
    tree = ast.parse("from hybridloc.app import x\ndef f():\n    from hybridloc.io import y\n")
    assert imports(tree) == [("hybridloc.app", False), ("hybridloc.io", True)]
    assert "app" not in ALLOWED["io"]
