"""The packages' layout as the README draws it: no import circles in either package (imports
inside functions count), each package's folders (the trainer's wings, the data package's folders)
import only the folders the README's Layout drawing points them to, each folder's ``__init__``
names every module it holds, and no product module imports test scaffolding."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PACKAGES = {"fnav_data": ROOT / "python" / "fnav_data", "fnav_train": ROOT / "src-train" / "fnav_train"}

#: The trainer's floors, top first: what each wing may import (besides the leaves ``errors``,
#: ``actions`` and ``atomic``, which import no wing). The README's Layout section draws this.
TRAINER_WINGS = {
    "cli": {"commands", "run"},
    "commands": {"train", "serve", "evaluate", "report", "run", "model"},
    "train": {"serve", "evaluate", "run", "model"},
    "report": {"evaluate", "run", "model"},
    "serve": {"run", "model"},
    "evaluate": {"model"},
    "run": {"model"},
    "model": set(),
}
LEAVES = {"errors", "actions", "atomic"}

#: The data package's folders, top first: what each may import besides its leaves (``errors``,
#: ``conventions``, ``pixels``: one module each, importing no folder). ``testing`` is test
#: scaffolding: it may import the product, no product module imports it.
DATA_FOLDERS = {
    "cli": {"commands"},
    "commands": {"pages", "features", "text", "shards", "world", "synthetic"},
    "pages": {"loader", "text", "shards"},
    "loader": {"features", "text", "shards"},
    "features": {"shards"},
    "text": {"shards"},
    "world": {"text"},
    "shards": set(),
    "synthetic": set(),
    "testing": {"synthetic"},
}
DATA_LEAVES = {"errors", "conventions", "pixels"}

#: Per package: its folders' imports and its leaves, as the README draws them.
FLOORS = {"fnav_train": (TRAINER_WINGS, LEAVES), "fnav_data": (DATA_FOLDERS, DATA_LEAVES)}
#: The modules of a package that only launch it: the face re-exports from every folder.
LAUNCHERS = {"(package)", "__main__"}


def modules(package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``package``."""
    base = PACKAGES[package]
    found = {}
    for path in sorted(base.rglob("*.py")):
        parts = list(path.relative_to(base.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


def imports(package: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports (at any depth of its code)."""
    known = modules(package)
    graph: dict[str, set[str]] = {}
    for name, path in known.items():
        here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                origin = node.module or ""
                if node.level:
                    origin = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
                for alias in node.names:
                    submodule = f"{origin}.{alias.name}"
                    if submodule in known:
                        targets.add(submodule)
                    elif not _extension_module(submodule):  # a name the module (or package) defines
                        targets.add(origin)
        graph[name] = {target for target in targets if target in known and target != name}
    return graph


def _extension_module(name: str) -> bool:
    """A compiled submodule (``fnav_data._core``: its stub ``_core.pyi`` stands beside it)."""
    package, _, leaf = name.rpartition(".")
    base = PACKAGES.get(package.split(".")[0])
    if base is None:
        return False
    folder = base.parent.joinpath(*package.split("."))
    return (folder / f"{leaf}.pyi").is_file()


def find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (its modules in order), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return path[path.index(target):] + [target]
            if target not in state:
                found = visit(target)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_no_import_circles(package):
    circle = find_circle(imports(package))
    assert circle is None, "import circle: " + " -> ".join(circle)


def test_find_circle_finds_one():
    assert find_circle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_circle({"a": {"b"}, "b": set()}) is None


def wing(module: str) -> str:
    return module.split(".")[1] if "." in module else "(package)"


@pytest.mark.parametrize("package", sorted(FLOORS))
def test_folders_import_only_the_folders_below_them(package):
    floors, leaves = FLOORS[package]
    wrong = []
    for module, targets in imports(package).items():
        here = wing(module)
        if here in LAUNCHERS:
            continue
        allowed = set() if here in leaves else floors[here]
        wrong += [f"{module} -> {target}" for target in sorted(targets)
                  if wing(target) != here and wing(target) not in allowed | leaves]
    assert not wrong, "imports against the layout (README, Layout): " + "; ".join(wrong)
    assert set(floors) | leaves == {wing(module) for module in modules(package)} - LAUNCHERS


def readme_drawing(package: str) -> tuple[dict[str, set[str]], set[str]]:
    """The README's Layout drawing of ``package``: each folder with the folders its arrow points
    to, and the leaf modules (a line naming ``.py`` files)."""
    block = README.read_text(encoding="utf-8").split("## Layout", 1)[1].split("```")[1]
    folders: dict[str, set[str]] = {}
    leaves: set[str] = set()
    current = None
    for line in block.splitlines():
        if line.startswith(f"  {package}/"):
            names = line.strip().split("  ")[0].removeprefix(f"{package}/")
            if "," in names:  # "errors.py, actions.py, atomic.py": the leaves
                current = None
                leaves |= {name.strip().removesuffix(".py").removesuffix(".rs") for name in names.split(",")}
            else:  # a folder ("train/") or a module drawn as one ("cli.py")
                current = names.removesuffix("/").removesuffix(".py").removesuffix(".rs")
                folders[current] = set()
        elif not line.startswith("    "):
            current = None  # the next package, or the end of the drawing
        if current is not None and "->" in line:
            folders[current] |= {target.rstrip("/") for target in line.split("->", 1)[1].split()}
    return folders, leaves


@pytest.mark.parametrize("package", sorted(FLOORS))
def test_the_readme_draws_the_folders_and_their_imports(package):
    floors, leaves = FLOORS[package]
    folders, drawn_leaves = readme_drawing(package)
    assert folders == floors, f"the README's Layout drawing of {package}: {folders}"
    assert drawn_leaves == leaves


@pytest.mark.parametrize("package", sorted(FLOORS))
def test_each_folder_names_its_modules(package):
    """A newcomer finds the room from the folder's docstring: every module is named there."""
    for module, path in modules(package).items():
        if path.name != "__init__.py" or module == package:
            continue
        named = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
        missing = [child.stem for child in sorted(path.parent.glob("*.py"))
                   if child.name != "__init__.py" and f".{child.stem}`" not in named]
        missing += [child.name for child in sorted(path.parent.iterdir())
                    if (child / "__init__.py").is_file() and f".{child.name}`" not in named]
        assert not missing, f"{path.relative_to(ROOT)}: its docstring does not name {missing}"


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_no_product_module_imports_test_scaffolding(package):
    """Fixtures apart: test and demo scaffolding lives in tests/ (e.g. ``tests/train/tiny_batches.py``,
    ``tests/train/learning_world.py``) or in a ``testing`` folder (``fnav_data.testing``), and no
    product module of either package imports it, or pytest."""
    scaffolding = {path.stem for path in (ROOT / "tests").rglob("*.py")} | {"tests", "bench", "pytest"}
    wrong = []
    for module, path in modules(package).items():
        if "testing" in module.split("."):
            continue  # scaffolding itself
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""] + [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            wrong += [f"{module} imports {name}" for name in names
                      if name.split(".")[0] in scaffolding or "testing" in name.split(".")]
    assert not wrong, "product code importing test scaffolding: " + "; ".join(wrong)


#: The Rust core's folders (crates/fnav-core/src), top first: which folders each uses besides the
#: leaves ``error``, ``episode`` and ``progress`` (which use no folder). The README draws this.
CORE = ROOT / "crates" / "fnav-core" / "src"
CORE_FOLDERS = {
    "audit": {"features", "store", "pixels"},
    "build": {"readers", "store", "pixels"},
    "features": {"store"},
    "readers": {"pixels"},
    "store": set(),
    "pixels": set(),
    "loader": set(),
}
CORE_LEAVES = {"error", "episode", "progress"}


def _crate_paths(code: str) -> set[str]:
    """The first segment of every ``crate::`` path in ``code``, grouped ones (``crate::{a, b::c}``) too."""
    names = set(re.findall(r"\bcrate::(\w+)", code))
    for match in re.finditer(r"\bcrate::\{", code):
        depth, end = 1, match.end()
        while depth and end < len(code):
            depth += {"{": 1, "}": -1}.get(code[end], 0)
            end += 1
        group = code[match.end():end - 1]
        while "{" in group:  # the nested groups' insides name no first segment
            group = re.sub(r"\{[^{}]*\}", "", group)
        names |= {item.strip().split("::")[0] for item in group.split(",")}
    return {name for name in names if name}


def core_uses() -> dict[str, set[str]]:
    """Each folder and leaf of fnav-core -> the others its code uses, its tests left out (a
    ``tests.rs`` file, or the ``#[cfg(test)] mod tests`` that ends a file)."""
    top = {path.name.removesuffix(".rs") for path in CORE.iterdir() if path.name != "lib.rs"}
    uses: dict[str, set[str]] = {name: set() for name in top}
    for path in sorted(CORE.rglob("*.rs")):
        parts = path.relative_to(CORE).parts
        if parts == ("lib.rs",) or path.name == "tests.rs":
            continue
        owner = parts[0].removesuffix(".rs")
        code = path.read_text(encoding="utf-8").split("#[cfg(test)]\nmod tests", 1)[0]
        uses[owner] |= {name for name in _crate_paths(code) if name in top and name != owner}
    return uses


def test_the_readme_draws_the_cores_folders():
    folders, leaves = readme_drawing("fnav-core")
    assert folders == CORE_FOLDERS, f"the README's Layout drawing of crates/fnav-core: {folders}"
    assert leaves == CORE_LEAVES
    assert set(core_uses()) == set(CORE_FOLDERS) | CORE_LEAVES, "a folder or leaf of fnav-core the README does not draw"


def test_core_folders_use_only_the_folders_below_them():
    wrong = [f"{owner} -> {used}" for owner, used_names in sorted(core_uses().items()) for used in sorted(used_names)
             if used not in CORE_LEAVES and used not in CORE_FOLDERS.get(owner, set())]
    assert not wrong, "crates/fnav-core uses against the layout (README, Layout): " + "; ".join(wrong)


def test_crate_paths_reads_grouped_uses():
    code = "use crate::error::{A, B};\nuse crate::{store::{x, y}, pixels::z};"
    assert _crate_paths(code) == {"error", "store", "pixels"}
