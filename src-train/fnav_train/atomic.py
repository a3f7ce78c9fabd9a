"""Files written whole or not at all: each goes to a temporary file beside its target, is synced,
and is renamed over the target, so a reader (or a rerun after a crash) sees the old file or the
new one, never half of one. Lines appended to a log are whole too (a failed append is cut off
again). A write that finds no space (ENOSPC, a full quota) raises
:class:`fnav_train.errors.DiskFullError`, saying what it needed, what is free and that nothing
half-written was left."""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from fnav_train.errors import DiskFullError, causes

#: errno values of a write that found no room: the device is full, or the user's quota is.
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
#: A write that failed with less than this left on its file system is taken for a full disk:
#: torch's zip writer (``torch.save``, which DCP's checkpoint files go through) reports the ENOSPC
#: it meets as "unexpected pos".
NEARLY_FULL_BYTES = 1 << 20


def fsync_dir(path: Path) -> None:
    """Makes a rename in ``path`` durable (where the file system allows opening a directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def no_space(error: BaseException) -> OSError | None:
    """The error behind ``error`` that says a disk (or quota) is full, or None."""
    return next((cause for cause in causes(error) if isinstance(cause, OSError) and cause.errno in NO_SPACE), None)


def byte_count(n: float) -> str:
    """A byte count for a message: 512 B, 3.1 MB, 2.0 GB (decimal units, as ``df -H`` shows)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{int(n)} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def no_space_reason(error: BaseException, directory: Path) -> str | None:
    """Why ``error`` means the disk under ``directory`` is full, or None: "no space left on device
    (ENOSPC)" for an ENOSPC (or EDQUOT) behind it; for another error while less than
    :data:`NEARLY_FULL_BYTES` are free there, that and what the write said."""
    if (full := no_space(error)) is not None:
        return f"{os.strerror(full.errno).lower()} ({errno.errorcode[full.errno]})"
    try:
        free = shutil.disk_usage(directory).free
    except OSError:
        return None
    if free >= NEARLY_FULL_BYTES:
        return None
    text = str(error).strip()
    said = f"{type(error).__name__}: {text.splitlines()[0] if text else ''}"
    return f"no space left on device (a write failed with {byte_count(free)} left there: {said})"


def space_report(reason: str, directory: Path, written: int | None = None, needed: int | None = None,
                 needed_from: str = "") -> str:
    """"REASON in DIR: ..." (:func:`no_space_reason`): what was written when it filled, what the
    write needed (when known; ``needed_from`` says how it is known) and what is free there now."""
    parts = []
    if written is not None:
        parts.append(f"{byte_count(written)} written when it filled")
    if needed is not None:
        parts.append(f"it needs {'about ' if needed_from else ''}{byte_count(needed)}{needed_from}")
    try:
        parts.append(f"{byte_count(shutil.disk_usage(directory).free)} free there now")
    except OSError:
        pass
    return f"{reason} in {directory}: {'; '.join(parts)}"


def replace_file(path: str | os.PathLike, write: Callable[[Path], None], needed: int | None = None) -> Path:
    """Calls ``write(temporary)`` to make the file, then renames it over ``path`` (its directory is
    made if needed); the temporary file is removed if anything fails. ``needed``: the file's size,
    when known, for the message of a full disk."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    temporary = Path(name)
    try:
        write(temporary)
        fd = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, path)
    except BaseException as e:
        written = temporary.stat().st_size if temporary.exists() else 0
        temporary.unlink(missing_ok=True)
        if (reason := no_space_reason(e, path.parent)) is not None:
            kept = "the earlier file is kept as it was" if path.exists() else "no file was made"
            raise DiskFullError(f"cannot write {path}: {space_report(reason, path.parent, written, needed)}; {kept} "
                                "(the temporary file is removed). Free space there and run the command again") from e
        raise
    fsync_dir(path.parent)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode("utf-8")
    return replace_file(path, lambda temporary: temporary.write_bytes(data), needed=len(data))


def append_text(path: str | os.PathLike, text: str) -> None:
    """Appends ``text`` (UTF-8; a log's line) to ``path``: whole, or not at all (a failed append is
    cut off again, so no half line is left for a reader)."""
    path = Path(path)
    data = memoryview(text.encode("utf-8"))
    # Unbuffered: a buffered file would retry the failed bytes when it is closed.
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        start = os.lseek(fd, 0, os.SEEK_END)
        try:
            written = 0
            while written < len(data):
                written += os.write(fd, data[written:])
        except BaseException as e:
            os.ftruncate(fd, start)
            if (reason := no_space_reason(e, path.parent)) is not None:
                raise DiskFullError(f"cannot append to {path}: {space_report(reason, path.parent, needed=len(data))};"
                                    " the file is as it was before. Free space there and run the command again") from e
            raise
    finally:
        os.close(fd)
