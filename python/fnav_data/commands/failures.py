"""What ``fnav-data`` prints when a command fails or is stopped: the message in terms of the
command's flags, a hint of what to do next, and the exit status of a stop."""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
import threading
from pathlib import Path

from fnav_data import errors
from fnav_data.commands.common import PROG


#: The command-line flag of each library option that errors name (OptionError.option).
_FLAGS = {
    "sources": "--source", "out": "--out", "max_history": "--max-history", "on_error": "--on-error",
    "shard_bytes": "--shard-size", "workers": "--workers", "name": "--name", "block_frames": "--block-frames",
    "threads": "--threads", "batch": "--batch", "eps": "--eps",
}


#: A full disk (or quota): what was being written is removed, and a rerun with space does the rest.
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


#: What rerunning the same command does after a stop or a full disk, per command.
_RERUN = {
    "build-shards": "a build starts again from the beginning (and writes the same bytes)",
    "merge": "the parts are untouched",
    "encode-features": "it keeps the blocks already encoded and encodes the others",
}


#: The signals that stop a command at a safe point; its exit status is then 128 + the signal's
#: number, as a shell reports a process the signal ended (130 for SIGINT, 143 for SIGTERM).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def describe(e: BaseException) -> str:
    """The message, with a library option named by its flag."""
    if isinstance(e, errors.OptionError) and e.option in _FLAGS:
        return f"{_FLAGS[e.option]}: {e.detail}"
    if isinstance(e, OSError) and e.errno in _NO_SPACE:
        return f"{e.filename}: {os.strerror(e.errno)} ({errno.errorcode[e.errno]})"
    return str(e)


def _existing_ancestor(path: str) -> Path:
    """``path`` or its nearest ancestor that exists (what a failed write removed is gone)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _part_holding(file: str | None, parts: list[str]) -> str | None:
    """The part (of ``merge``'s) that ``file`` lies in, if any."""
    if not file:
        return None
    resolved = Path(file).resolve()
    return next((part for part in parts if resolved.is_relative_to(Path(part).resolve())), None)


def hint(e: BaseException, args: argparse.Namespace) -> str | None:
    """What to do next, in terms of this command line (the library's messages name no flags)."""
    path = getattr(args, "path", None) or getattr(args, "out", None) or "DIR"
    if isinstance(e, OSError) and e.errno in _NO_SPACE:
        then = f"; {_RERUN[args.command]}" if args.command in _RERUN else ""
        where = _existing_ancestor(e.filename) if e.filename else path
        return f"free space on the file system of {where}, then rerun the same command{then}"
    if isinstance(e, errors.InputError) and getattr(args, "on_error", None) == "fail":
        return "fix the input, or pass --on-error skip to leave bad episodes out (they are listed)"
    if isinstance(e, errors.DatasetExistsError):
        return "pass --overwrite to replace it"
    if isinstance(e, errors.OptionError) and e.option == "name" and args.command == "encode-features":
        return "choose another --name, or pass --overwrite to replace the cache"
    if isinstance(e, errors.NotFoundError) and e.what == "feature statistics":
        return f"compute them with `fnav-data feature-stats {path} {e.name}`"
    if isinstance(e, errors.UsageError) and args.command == "feature-stats":  # an unfinished cache
        return f"finish it with `fnav-data encode-features {path} --encoder ENCODER --name {args.name}` (it resumes)"
    if isinstance(e, errors.NotFoundError) and e.what == "feature cache":
        return f"make it with `fnav-data encode-features {path} --encoder ENCODER --name {e.name}`"
    if isinstance(e, errors.CorruptDatasetError):
        damaged_part = _part_holding(e.file, getattr(args, "parts", None) or [])
        if damaged_part is not None:
            return (f"`fnav-data verify {damaged_part}` lists every damaged file of that part; rebuild it with "
                    f"its `build-shards ... --part` command, then merge again")
        if e.problem in ("stale", "unverifiable") and args.command == "encode-features":
            return "pass --overwrite to encode the cache afresh"
        if e.problem == "unverifiable":
            return "rebuild it with `fnav-data build-shards ... --overwrite`"
        return f"`fnav-data verify {path}` lists every damaged file"
    if isinstance(e, errors.NotADatasetError):
        return "build one with `fnav-data build-shards --source ... --out DIR`"
    return None


class StopOnSignals:
    """While a command runs, SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main thread
    (a long native call stops at its next safe point, see ``fnav_data.errors.Interrupted``) and are
    recorded; after the first, both are back to their default, so a second one ends the process
    at once (as a kill would, which leaves the output sound too)."""

    def __init__(self):
        self.received: list[int] = []
        self._previous: dict[int, object] = {}

    def _on_signal(self, signum, frame) -> None:
        self.received.append(signum)
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_DFL)
        raise KeyboardInterrupt

    def __enter__(self) -> StopOnSignals:
        if threading.current_thread() is threading.main_thread():  # only it may set handlers
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def report(self, e: KeyboardInterrupt, args: argparse.Namespace) -> int:
        """Prints where the command stopped and what a rerun does; returns the exit status."""
        signum = self.received[0] if self.received else signal.SIGINT
        name = signal.Signals(signum).name
        if not isinstance(e, errors.Interrupted):  # not inside a stoppable call: nothing to say of it
            print(f"{PROG}: {name} received", file=sys.stderr)
            return 128 + signum
        print(f"{PROG}: {name} received: {e}", file=sys.stderr)
        if args.command in _RERUN:
            print(f"{PROG}: hint: rerun the same command; {_RERUN[args.command]}", file=sys.stderr)
        return 128 + signum
