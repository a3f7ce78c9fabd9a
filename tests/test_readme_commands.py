"""Every shell command the READMEs, docs/ and both CLIs' --help show names what exists: the `fnav-data` and
`fnav-train` subcommands and each flag it passes them, the scripts, benchmarks and recipes of
this repository, and no link that leaves it."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from fnav_data import cli as data_cli
from fnav_train import cli as train_cli

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "src-train" / "README.md", ROOT / "bench" / "README.md",
         *sorted((ROOT / "docs").glob("*.md"))]
#: Paths a command may name that the command makes or the user provides (not in the repository).
REPOSITORY_PREFIXES = ("src-train/", "scripts/", "bench/", "tests/", "docs/", "python/", "crates/")


def _commands(page: Path) -> list[str]:
    """The shell commands of the page's ```bash blocks, continuation lines joined."""
    text = page.read_text(encoding="utf-8")
    commands = []
    for block in re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                commands.append(line)
    return commands


def _subcommand_options(parser: argparse.ArgumentParser) -> dict[str, set[str]]:
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {s for action in sub._actions for s in action.option_strings}
            for name, sub in subparsers.choices.items()}


PROGRAMS = {"fnav-data": _subcommand_options(data_cli.build_parser()),
            "fnav-train": _subcommand_options(train_cli.build_parser())}


def _program_and_words(command: str) -> tuple[str, list[str]] | None:
    try:
        words = shlex.split(command)
    except ValueError:
        return None
    if words[:1] == ["torchrun"] and "fnav_train.cli" in words:
        return "fnav-train", words[words.index("fnav_train.cli") + 1:]
    if words and words[0] in PROGRAMS:
        return words[0], words[1:]
    return None


def _help_commands(parser: argparse.ArgumentParser) -> list[str]:
    """The example commands of a CLI's --help texts (its own and every subcommand's)."""
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    texts = [parser.epilog or ""]
    texts += [f"{sub.description or ''}\n{sub.epilog or ''}" for sub in subparsers.choices.values()]
    commands = []
    for text in texts:
        for line in re.sub(r"\\\n\s*", " ", text).splitlines():
            line = line.split(" #")[0].strip()
            if line.startswith(("fnav-data ", "fnav-train ", "torchrun ")):
                commands.append(line)
    return commands


HELP = Path("--help")
CASES = [(page, command) for page in PAGES for command in _commands(page)]
CASES += [(HELP, command) for parser in (data_cli.build_parser(), train_cli.build_parser())
          for command in _help_commands(parser)]


@pytest.mark.parametrize(("page", "command"), CASES,
                         ids=[f"{p if p == HELP else p.relative_to(ROOT)}: {c[:60]}" for p, c in CASES])
def test_a_shown_command_names_what_exists(page, command):
    found = _program_and_words(command)
    if found is not None:
        program, words = found
        subcommand = words[0]
        assert subcommand in PROGRAMS[program], f"{page.name}: `{program} {subcommand}` is not a subcommand"
        for word in words[1:]:
            flag = word.split("=")[0]
            if flag.startswith("--"):
                assert flag in PROGRAMS[program][subcommand], f"{page.name}: `{program} {subcommand}` has no {flag}"
    for word in shlex.split(command):
        path = word.split("=", 1)[-1]
        if path.startswith(REPOSITORY_PREFIXES) and re.search(r"\.(py|sh|yaml|md)$", path):
            assert (ROOT / path).exists(), f"{page.name}: `{command}` names {path}, which does not exist"


def test_no_page_links_outside_the_repository():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#]+)", page.read_text(encoding="utf-8")):
            if target.startswith(("http://", "https://")):
                continue
            resolved = (page.parent / target).resolve()
            assert resolved.is_relative_to(ROOT), f"{page.relative_to(ROOT)} links {target}, outside the repository"
            assert resolved.exists(), f"{page.relative_to(ROOT)} links {target}, which does not exist"
