"""The house rules of the layout (DESIGN §2, issue 16), checked on the source: which rooms may import which."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.helpers.paths import ROOT

SERVICE = ROOT / "service"

# room -> module prefixes it must not import
FORBIDDEN = {
    "service.core": ("service.api", "service.jobs", "service.training", "service.usecases", "service.schemas",
                     "service.cli", "service.runtime", "service.benchmarks", "service.procedural", "fastapi",
                     "starlette", "pydantic", "pydantic_settings", "sse_starlette", "uvicorn"),
    "service.jobs": ("service.api", "service.core", "service.usecases", "service.schemas", "service.training",
                     "service.cli", "service.runtime", "fastapi"),
    "service.schemas": ("service.api", "service.jobs", "service.usecases", "service.training", "service.cli"),
    "service.usecases": ("service.api", "service.cli", "service.training", "fastapi"),
    "service.training": ("service.api", "service.jobs", "service.usecases", "service.cli"),
    "service.procedural": ("service.api", "service.jobs", "service.usecases", "service.training", "service.cli"),
}


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    return out


def _sources() -> list[Path]:
    return sorted(p for p in SERVICE.rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("room", sorted(FORBIDDEN))
def test_rooms_import_only_what_the_layout_allows(room):
    bad = []
    for path in _sources():
        module = _module(path)
        if module != room and not module.startswith(room + "."):
            continue
        for line, name in _imports(path):
            if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[room]):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


def _public_functions(tree: ast.Module):
    """Module-level functions and the methods of module-level classes whose names do not start with ``_``."""
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            yield from (m for m in node.body if isinstance(m, ast.FunctionDef | ast.AsyncFunctionDef))


def test_public_functions_are_type_annotated():
    missing = []
    for path in _sources():
        for node in _public_functions(ast.parse(path.read_text())):
            if node.name.startswith("_"):
                continue
            args = [a for a in (*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs)
                    if a.arg not in ("self", "cls")]
            star = [a for a in (node.args.vararg, node.args.kwarg) if a is not None]
            if node.returns is None or any(a.annotation is None for a in (*args, *star)):
                missing.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert not missing, f"{len(missing)} public functions without full type hints:\n" + "\n".join(missing)
