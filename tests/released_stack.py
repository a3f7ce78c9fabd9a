"""The released FutureNav code as a test oracle, run in its own interpreter.

The release (``../shared/reference/futurenav-release``) was written against transformers 4.57 and
does not import under the project's 5.x, so a parity test runs it in a subprocess: the project's
Python and torch, with the pinned released stack (``scripts/setup-released.sh``, a ``pip --target``
folder) and the release's ``src/`` first on ``PYTHONPATH``. The two sides exchange weights and
tensors as files (safetensors / ``torch.save``); nothing from the release is imported into this
process, and no product module imports this one.

``released_python(script, *args)`` runs a script of the tests (``tests/train/released/*.py``) that
way; ``needs_release`` skips a test, saying why, where ``../shared/reference`` is absent (a user's
fresh clone); a missing released stack is a missing test dependency (a failure under
``FNAV_STRICT_SKIPS=1``: ``scripts/test.sh`` installs it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from strict_skips import MISSING_DEPENDENCY

ROOT = Path(__file__).resolve().parents[1]
#: The released FutureNav checkout (read-only; never copied from).
RELEASE = ROOT.parent / "shared" / "reference" / "futurenav-release"
#: The pinned released stack (transformers 4.57.1, ...), made by scripts/setup-released.sh.
RELEASED_ENV = Path(os.environ.get("FNAV_RELEASED_ENV", Path.home() / ".cache" / "fnav" / "released"))
#: The scripts that run on the released side.
RELEASED_SCRIPTS = Path(__file__).resolve().parent / "train" / "released"


def _skip_reason() -> str | None:
    if not RELEASE.is_dir():
        return f"the released FutureNav code is not at {RELEASE} (../shared/reference, absent in a fresh clone)"
    if not (RELEASED_ENV / ".fnav-requirements.sha256").is_file():
        return (f"{MISSING_DEPENDENCY} the released stack at {RELEASED_ENV} "
                "(bash scripts/setup-released.sh makes it)")
    return None


#: Marks a test that runs the released code.
needs_release = pytest.mark.skipif(_skip_reason() is not None, reason=str(_skip_reason()))


def released_environment(threads: int = 2) -> dict[str, str]:
    """The environment of a released-side process: its stack and ``src/`` (and the release root,
    for ``eval/``) before anything else on ``PYTHONPATH``, offline, ``threads`` intra-op threads."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    paths = [RELEASED_ENV, RELEASE / "src", RELEASE / "eval", RELEASE, RELEASED_SCRIPTS]
    env.update(PYTHONPATH=os.pathsep.join(str(p) for p in paths), HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1",
               OMP_NUM_THREADS=str(threads), TOKENIZERS_PARALLELISM="false")
    return env


def released_python(script: str, *args: str | os.PathLike, timeout: float = 900) -> str:
    """Runs ``tests/train/released/<script>`` with ``args`` on the released stack; returns its
    standard output. A failure raises with the script's output, so the test says what broke."""
    command = [sys.executable, str(RELEASED_SCRIPTS / script), *map(str, args)]
    done = subprocess.run(command, env=released_environment(), capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise AssertionError(f"released side {script} exited {done.returncode}:\n{done.stdout[-4000:]}\n"
                             f"{done.stderr[-8000:]}")
    return done.stdout
