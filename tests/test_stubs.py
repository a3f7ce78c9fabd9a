"""The hand-written stubs (python/fnav_data/_core.pyi) match the native module: every public
name in one exists in the other, and every stubbed method exists on its class."""

from __future__ import annotations

import ast
from pathlib import Path

from fnav_data import _core

STUB = Path(__file__).resolve().parents[1] / "python" / "fnav_data" / "_core.pyi"


def stub_names():
    tree = ast.parse(STUB.read_text())
    names, methods = set(), {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
            names.add(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            methods[node.name] = {
                n.name for n in node.body if isinstance(n, ast.FunctionDef) and (not n.name.startswith("_") or n.name == "__len__")
            }
    return names, methods


def test_every_public_name_is_stubbed_and_exists():
    names, _ = stub_names()
    public = {n for n in dir(_core) if not n.startswith("_")} | {"__version__"}
    names.discard("__version__")
    public.discard("__version__")
    assert names == public, f"only in stub: {sorted(names - public)}; only in module: {sorted(public - names)}"


def test_every_stubbed_method_exists():
    _, methods = stub_names()
    for cls, expected in methods.items():
        missing = {m for m in expected if not hasattr(getattr(_core, cls), m)}
        assert not missing, f"{cls} lacks {sorted(missing)}"
