"""Pointers that resolve: every "see X" a reader can follow names something in the repository.

What is checked, in the code (comments, docstrings), the READMEs and docs/:

* no pointer into the design notes that live outside the repository (``DESIGN.md``, ``DESIGN §N``)
  and no numbered-section pointer (``§N``): docs/design.md has named sections, not numbers;
* a path into the repository (``docs/design.md``, ``tests/train/tiny_batches.py``,
  ``fnav_train/model/batch.py``, ...) names a file that exists; a section named beside a
  Markdown file (``docs/design.md, "Model"``, or a link's ``#anchor``) is one of its headings;
* a relative link of a Markdown file (``[text](path)``) names a file that exists;
* a test named as ``test_model.py::test_name`` (or ``tests/train/test_model.py::test_name``, and a
  ``::test_other`` after it in the same list) is a function or class of that test file;
* a dotted name of either package (``fnav_data.loader.BATCH_KEYS``, ``:func:`fnav_train.model.export.load_exported```),
  in Python's comments and strings and anywhere in the other files, is a module of the package, or
  a name that module defines or imports (and, below a class, a member of the class).

Only forms that resolve without guessing are read; anything else in prose is left alone.
"""

from __future__ import annotations

import ast
import functools
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Where the pointers are read: the code of both packages, the core, tests, benchmarks, scripts,
#: and the documentation.
SOURCES = [*ROOT.glob("python/fnav_data/**/*.py"), *ROOT.glob("python/fnav_data/*.pyi"),
           *ROOT.glob("src-train/fnav_train/**/*.py"), *ROOT.glob("crates/*/src/**/*.rs"),
           *ROOT.glob("tests/**/*.py"), *ROOT.glob("bench/*.py"), *ROOT.glob("scripts/*.sh"),
           *ROOT.glob("docs/*.md"), ROOT / "README.md", ROOT / "src-train" / "README.md",
           ROOT / "bench" / "README.md"]
PACKAGE_ROOTS = {"fnav_data": ROOT / "python", "fnav_train": ROOT / "src-train"}

OUTSIDE_DESIGN = re.compile(r"\bDESIGN(?:\.md)?\b|§\s*\d")
#: A path from the repository root, or from a package's folder (``fnav_train/...``).
REPO_PATH = re.compile(r"(?<![\w/.$<{-])((?:docs|tests|bench|scripts|src-train|python|crates|fnav_train|fnav_data)"
                       r"/[\w./-]*\w\.(?:md|pyi|py|rs|sh|yaml|toml))\b(?:#([\w-]+)|, \"([^\"]+)\")?")
MARKDOWN_LINK = re.compile(r"\]\(([^)\s]+)\)")
TEST_NAME = re.compile(r"((?:[\w-]+/)*test_\w+\.py)?::(\w+)")
DOTTED = re.compile(r"(?<![\w.])((?:fnav_data|fnav_train)(?:\.[A-Za-z_]\w*)+)")


def _files() -> list[Path]:
    # Not this file: its docstring shows the forms it refuses.
    return sorted({path for path in SOURCES if path.is_file() and "target" not in path.parts} - {Path(__file__)})


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _where(path: Path, text: str, offset: int) -> str:
    return f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, offset) + 1}"


@functools.cache
def headings(path: Path) -> dict[str, str]:
    """A Markdown file's headings: GitHub's anchor of each -> its text (code blocks skipped)."""
    found, fenced = {}, False
    for line in _text(path).splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,6} ", line):
            title = line.lstrip("#").strip()
            anchor = re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")
            found[anchor] = title
    return found


def resolve_path(name: str, beside: Path) -> Path | None:
    for base in (ROOT, ROOT / "python", ROOT / "src-train", beside.parent):
        if (base / name).exists():
            return base / name
    return None


def test_no_pointer_leaves_the_repository():
    wrong = [f"{_where(path, text, hit.start())}: {hit.group(0)!r}"
             for path in _files() for text in [_text(path)] for hit in OUTSIDE_DESIGN.finditer(text)]
    assert not wrong, ("pointers into the design notes outside the repository or to numbered sections "
                       "(name a docs/design.md section instead): " + "; ".join(wrong))


def test_paths_and_sections_exist():
    wrong = []
    for path in _files():
        text = _text(path)
        for hit in REPO_PATH.finditer(text):
            name, anchor, section = hit.groups()
            target = resolve_path(name, path)
            if target is None:
                wrong.append(f"{_where(path, text, hit.start())}: no file {name}")
            elif anchor and target.suffix == ".md" and anchor not in headings(target):
                wrong.append(f"{_where(path, text, hit.start())}: {name} has no section #{anchor}")
            elif section and target.suffix == ".md" and section not in headings(target).values():
                wrong.append(f"{_where(path, text, hit.start())}: {name} has no section {section!r}")
    assert not wrong, "; ".join(wrong)


def test_markdown_links_resolve():
    wrong = []
    for path in _files():
        if path.suffix != ".md":
            continue
        text = _text(path)
        for hit in MARKDOWN_LINK.finditer(text):
            link = hit.group(1)
            if re.match(r"[a-z]+:", link):
                continue  # https:, mailto:, file:
            name, _, anchor = link.partition("#")
            target = (path.parent / name).resolve() if name else path
            if not target.exists():
                wrong.append(f"{_where(path, text, hit.start())}: no file {link}")
            elif anchor and target.suffix == ".md" and anchor not in headings(target):
                wrong.append(f"{_where(path, text, hit.start())}: {name or path.name} has no section #{anchor}")
    assert not wrong, "; ".join(wrong)


def module_file(dotted: str) -> Path | None:
    """The file of a module of either package (a package's ``__init__.py``, a stub for ``_core``)."""
    parts = dotted.split(".")
    base = PACKAGE_ROOTS[parts[0]].joinpath(*parts)
    for candidate in (base / "__init__.py", base.with_suffix(".py"), base.with_suffix(".pyi")):
        if candidate.is_file():
            return candidate
    return None


@functools.cache
def top_level(path: Path) -> dict[str, ast.AST | str]:
    """What a module defines at its top level: name -> its class or function node, or the dotted
    origin of a name it imports (``"fnav_data.text.chat.IGNORE_INDEX"``), or ``""``; under ``"*"``
    the modules it imports every name of."""
    tree = ast.parse(_text(path))
    names: dict[str, ast.AST | str] = {}
    package = ".".join(path.relative_to(next(r for r in PACKAGE_ROOTS.values() if r in path.parents)).parts[:-1])
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node in tree.body:
            names[node.name] = node
        elif isinstance(node, ast.Assign) and node in tree.body:
            for target in node.targets:
                for name in ast.walk(target):
                    if isinstance(name, ast.Name):
                        names.setdefault(name.id, "")
            if any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets):  # a lazy face
                for key, value in zip(node.value.keys, node.value.values):
                    names.setdefault(key.value, f"{package}.{value.value}.{key.value}")
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node in tree.body:
            names.setdefault(node.target.id, "")
        elif isinstance(node, ast.ImportFrom):
            origin = node.module or ""
            if node.level:
                origin = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + [origin])
            for alias in node.names:
                if alias.name == "*":
                    names.setdefault("*", []).append(origin.strip("."))
                else:
                    names.setdefault(alias.asname or alias.name, f"{origin.strip('.')}.{alias.name}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                names.setdefault(alias.asname or alias.name.split(".")[0], "")
    return names


def resolves(dotted: str, depth: int = 0) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        path = module_file(".".join(parts[:cut]))
        if path is not None:
            break
    else:
        return False
    rest = parts[cut:]
    if not rest:
        return True
    defined = top_level(path).get(rest[0])
    if defined is None:  # perhaps one of the names a star import brings
        return any(resolves(".".join([origin, *rest]), depth + 1) for origin in top_level(path).get("*", [])
                   if origin.split(".")[0] in PACKAGE_ROOTS and depth <= 3)
    if isinstance(defined, str):  # imported: follow it once into the package it came from
        return (not defined or len(rest) == 1 or depth > 3 or defined.split(".")[0] not in PACKAGE_ROOTS
                or resolves(".".join([defined, *rest[1:]]), depth + 1))
    if isinstance(defined, ast.ClassDef) and len(rest) > 1:
        members = {node.name for node in defined.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
        for node in defined.body:
            targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
            members |= {t.id for t in targets if isinstance(t, ast.Name)}
        return rest[1] in members or bool(defined.bases)  # an inherited member is not looked for
    return True


def test_resolver_finds_and_refuses():
    assert resolves("fnav_train.model.batch.INPUT_KEYS") and resolves("fnav_train.model.batch")
    assert resolves("fnav_train.FutureNavModel") and resolves("fnav_data._core.VGGT_WIDTH")
    assert resolves("fnav_train.model.futurenav.FutureNavModel.from_released_checkpoint")
    assert not resolves("fnav_train.model.spatial.preprocess_frames_644")
    assert not resolves("fnav_train.run_config") and not resolves("fnav_data.torch.BATCH_KEYS")


def prose(path: Path) -> list[tuple[int, str]]:
    """``(line, text)`` of what a reader reads as prose: a Python file's comments and strings (its
    code is checked by running it), another file whole."""
    text = _text(path)
    if path.suffix not in (".py", ".pyi"):
        return [(1, text)]
    return [(token.start[0], token.string) for token in tokenize.generate_tokens(io.StringIO(text).readline)
            if token.type in (tokenize.COMMENT, tokenize.STRING)
            or token.type == getattr(tokenize, "FSTRING_MIDDLE", None)]


@pytest.mark.parametrize("package", sorted(PACKAGE_ROOTS))
def test_dotted_names_resolve(package):
    wrong = []
    for path in _files():
        for line, text in prose(path):
            for hit in DOTTED.finditer(text):
                name = hit.group(1)
                if name.split(".")[0] == package and not resolves(name):
                    wrong.append(f"{path.relative_to(ROOT)}:{line + text.count(chr(10), 0, hit.start())}: {name}")
    assert not wrong, "names of no module or definition: " + "; ".join(wrong)


@functools.cache
def definitions(path: Path) -> set[str]:
    """The functions and classes of a file, at any depth."""
    return {node.name for node in ast.walk(ast.parse(_text(path)))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}


def test_named_tests_exist():
    by_name: dict[str, list[Path]] = {}
    for test_file in ROOT.glob("tests/**/test_*.py"):
        by_name.setdefault(test_file.name, []).append(test_file)
    wrong = []
    for path in _files():
        for line, text in prose(path):
            named = None
            for hit in TEST_NAME.finditer(text):
                name, test = hit.groups()
                if name is None:  # "::test_other" goes on with the file named before it
                    if named is None:
                        continue
                    name = named
                named = name
                files = [ROOT / name] if "/" in name else by_name.get(name, [])
                if not any(test in definitions(file) for file in files if file.is_file()):
                    at = line + text.count(chr(10), 0, hit.start())
                    wrong.append(f"{path.relative_to(ROOT)}:{at}: {name}::{test}")
    assert not wrong, "tests that are not there: " + "; ".join(wrong)
