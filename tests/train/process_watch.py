"""A trainer command run as a subprocess that a test watches and acts on: signalled, or one of its
torchrun workers killed, at a point the test observes (a log line, a file the command writes),
never at a guessed time. stdout and stderr go to files (a pipe nobody reads would stall it).

>>> watched = Watched([sys.executable, "-m", "fnav_train.cli", "train", ...], tmp_path)   # doctest: +SKIP
>>> watched.wait_for(lambda: len(read_log(run)) >= 2, "two logged steps")                  # doctest: +SKIP
>>> os.kill(watched.pid, signal.SIGINT); code = watched.finish()                           # doctest: +SKIP
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

POLL_S = 0.005


class Watched:
    """``cmd`` running, its output in ``directory/NAME.out`` and ``.err``."""

    def __init__(self, cmd: list[str], directory: Path, name: str = "command", env: dict | None = None):
        self.cmd = cmd
        self.out_path, self.err_path = Path(directory) / f"{name}.out", Path(directory) / f"{name}.err"
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.process = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                            env={**os.environ, **(env or {})})
        self.pid = self.process.pid

    @property
    def out(self) -> str:
        return self.out_path.read_text(errors="replace")

    @property
    def err(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_for(self, condition, what: str, timeout_s: float = 120) -> None:
        """Polls ``condition()`` until it holds; fails the test if the command ends first or
        ``timeout_s`` passes (saying ``what`` it waited for)."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if self.process.poll() is not None:
                pytest.fail(f"the command ended (exit {self.process.returncode}) before {what}\nstdout:\n{self.out}\n"
                            f"stderr:\n{self.err}")
            if time.monotonic() > deadline:
                self.process.kill()
                pytest.fail(f"no {what} within {timeout_s} s\nstderr:\n{self.err}")
            time.sleep(POLL_S)

    def finish(self, timeout_s: float = 120) -> int:
        """Its exit status (killing it, and failing the test, if it runs past ``timeout_s``)."""
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            pytest.fail(f"the command did not end within {timeout_s} s\nstderr:\n{self.err}")

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue  # ended meanwhile
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def torchrun_workers(agent: int) -> dict[int, int]:
    """Rank -> process id of the workers a torchrun agent started (its children, by their RANK)."""
    workers = {}
    for pid in children(agent):
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        ranks = [int(item[5:]) for item in environ if item.startswith(b"RANK=")]
        if ranks:
            workers[ranks[0]] = pid
    return workers
