"""Training checkpoints with ``torch.distributed.checkpoint`` (DCP): written by every rank,
complete only once renamed, checked before use.

Layout under ``RUN/checkpoints/``::

    .tmp-step-0000300/     being written (every rank's DCP files, then checkpoint.json)
    step-0000300/          complete: renamed from the temporary name after checkpoint.json
        .metadata          DCP metadata (what each file holds)
        __0_0.distcp ...   DCP data, one or more files per rank
        checkpoint.json    step, world size, every file's size and SHA-256 (written last, by rank 0)
    latest                 "step-0000300": written after the rename (temporary file + rename)

What a checkpoint holds is the caller's ``app_state``: a mapping of names to tensors, state dicts
or :class:`torch.distributed.checkpoint.stateful.Stateful` objects (:class:`ModelOptimizerState`
for the sharded model and optimizer, :class:`ObjectState` for small Python state such as the
scheduler, the sampler position or RNG states). Keys that differ per rank (``rng.rank_00001``)
are saved by that rank; :meth:`CheckpointManager.load` loads only the keys the checkpoint has.

:meth:`CheckpointManager.load` takes the newest checkpoint that passes :func:`checkpoint_problem`
(renamed, checkpoint.json and DCP metadata readable, every file present at its size) and whose
files still hash to what was written (:func:`checkpoint_damage`: a changed byte inside a weight
is otherwise loaded silently), and loads it; each one skipped is reported with what was wrong,
naming the file. A checkpoint that fails while loading is skipped the same way (DCP's
``CheckpointException`` derives from ``BaseException``; only ``KeyboardInterrupt`` and
``SystemExit`` are let through).

A save that fails for want of space (ENOSPC on any rank, in DCP's files, checkpoint.json or
``latest``) raises :class:`CheckpointError` on every rank, saying what it needed and what is free;
its temporary directory is removed and every earlier checkpoint stays as it was, so ``load`` takes
the newest of those (``tests/train/test_train_disk_full.py``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import pickle
import re
import shutil
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.distributed.checkpoint as dcp
from torch import nn
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_state_dict,
    set_model_state_dict,
    set_state_dict,
)
from torch.distributed.checkpoint.stateful import Stateful

from fnav_train.atomic import fsync_dir, no_space_reason, space_report, write_text
from fnav_train.errors import FnavTrainError

__all__ = [
    "CheckpointError",
    "CheckpointManager",
    "LoadedCheckpoint",
    "ModelOptimizerState",
    "ObjectState",
    "checkpoint_damage",
    "checkpoint_problem",
    "load_checkpoint_weights",
    "load_failure",
    "step_dir_name",
]

STEP_DIR = re.compile(r"^step-(\d{7,})$")
TEMPORARY_PREFIX = ".tmp-"
LATEST = "latest"
MANIFEST = "checkpoint.json"
DCP_METADATA = ".metadata"
FORMAT = "fnav-train-checkpoint"
#: 2: checkpoint.json records each file's SHA-256 (version 1 checkpoints, without, still load).
VERSION = 2
#: The checksum checkpoint.json records for each file, under this key.
CHECKSUM = "sha256"


class CheckpointError(FnavTrainError, RuntimeError):
    """No usable checkpoint, or one that cannot be written; the message says which and why."""


def step_dir_name(step: int) -> str:
    return f"step-{step:07d}"


# ------------------------------------------------------------------------------- app state
class ModelOptimizerState(Stateful):
    """The model and optimizer as DCP state (``get_state_dict`` / ``set_state_dict``: fully
    qualified names, sharded tensors for FSDP, nothing of the DDP wrapper). ``include_frozen=False``
    leaves out parameters that do not train (rebuilt from the model config on resume)."""

    def __init__(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, include_frozen: bool = False):
        self.model, self.optimizer = model, optimizer
        self.options = StateDictOptions(ignore_frozen_params=not include_frozen)

    def state_dict(self) -> dict[str, Any]:
        model_state, optimizer_state = get_state_dict(self.model, self.optimizer, options=self.options)
        return {"model": model_state, "optim": optimizer_state}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # DCP has filled every key of state_dict() from the checkpoint; frozen parameters left
        # out of it keep the values the model was built with.
        options = StateDictOptions(ignore_frozen_params=self.options.ignore_frozen_params, strict=False)
        set_state_dict(self.model, self.optimizer, model_state_dict=state_dict["model"],
                       optim_state_dict=state_dict["optim"], options=options)


class ObjectState(Stateful):
    """Small Python state (picklable) stored as one DCP byte item: ``get`` is called at save,
    ``put`` with the saved value at load."""

    def __init__(self, get: Callable[[], Any], put: Callable[[Any], None]):
        self.get, self.put = get, put

    def state_dict(self) -> dict[str, Any]:
        return {"pickle": io.BytesIO(pickle.dumps(self.get()))}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        blob = state_dict["pickle"]
        blob.seek(0)
        self.put(pickle.loads(blob.read()))


# ------------------------------------------------------------------------------- checking
def _read_manifest(path: Path) -> dict:
    with open(path / MANIFEST, encoding="utf-8") as f:
        manifest = json.load(f)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"format {manifest.get('format') if isinstance(manifest, dict) else manifest!r}, "
                         f"not {FORMAT!r}")
    for key in ("files", CHECKSUM):
        if not isinstance(manifest.get(key, {}), dict):
            raise ValueError(f"{key!r} is not an object")
    return manifest


def checkpoint_problem(path: Path) -> str | None:
    """What makes the checkpoint directory unusable, or None when it is complete: it exists,
    ``checkpoint.json`` and the DCP ``.metadata`` read, and every file they name is there at its
    size."""
    path = Path(path)
    if not path.is_dir():
        return "the directory does not exist"
    if not (path / MANIFEST).is_file():
        return f"{MANIFEST} is missing (the checkpoint was not finished)"
    try:
        manifest = _read_manifest(path)
    except (OSError, ValueError) as e:
        return f"{MANIFEST} is unreadable: {e}"
    match = STEP_DIR.match(path.name)
    if match and int(match.group(1)) != manifest.get("step"):
        return f"{MANIFEST} says step {manifest.get('step')}, the directory name step {int(match.group(1))}"
    for name, size in sorted(manifest.get("files", {}).items()):
        file = path / name
        if not file.is_file():
            return f"file {name} is missing"
        if file.stat().st_size != size:
            return f"file {name} has {file.stat().st_size} bytes, {size} were written"
    # The metadata is a pickle: its recorded checksum (a small file) is checked before it is read.
    recorded = manifest.get(CHECKSUM, {}).get(DCP_METADATA)
    metadata_file = path / DCP_METADATA
    if recorded is not None and metadata_file.is_file() and _digests(path, [DCP_METADATA])[DCP_METADATA] != recorded:
        return (f"the DCP metadata ({DCP_METADATA}) is unreadable: file {metadata_file} does not match its {CHECKSUM} "
                f"in {MANIFEST} (its bytes changed)")
    try:
        metadata = dcp.FileSystemReader(str(path)).read_metadata()
        for item, info in (getattr(metadata, "storage_data", None) or {}).items():
            file = path / info.relative_path
            if not file.is_file():
                return f"file {info.relative_path} is missing (holds {item.fqn})"
            if file.stat().st_size < info.offset + info.length:
                return f"file {info.relative_path} is truncated (holds {item.fqn})"
    except Exception as e:  # whatever the failure, the checkpoint cannot be used
        return f"the DCP metadata ({DCP_METADATA}) is unreadable: {type(e).__name__}: {e}"
    return None


def _digests(directory: Path, names: list[str]) -> dict[str, str]:
    digests = {}
    for name in names:
        with open(directory / name, "rb") as f:
            digests[name] = hashlib.file_digest(f, CHECKSUM).hexdigest()
    return digests


def checkpoint_damage(path: Path) -> str | None:
    """The first file of a complete checkpoint whose bytes are not the ones written (its SHA-256
    in checkpoint.json), or None. Reads every file; a checkpoint written before checksums were
    recorded (version 1) passes."""
    path = Path(path)
    recorded = _read_manifest(path).get(CHECKSUM) or {}
    for name, digest in sorted(recorded.items()):
        try:
            found = _digests(path, [name])[name]
        except OSError as e:
            return f"file {path / name} is unreadable: {e}"
        if found != digest:
            return (f"file {path / name} does not match its {CHECKSUM} in {MANIFEST} (its bytes changed after "
                    "it was written)")
    return None


def load_failure(error: BaseException) -> str:
    """A line for a checkpoint that failed while loading; re-raises what must stop the program
    (DCP's errors derive from ``BaseException``, so callers catch that and ask here)."""
    if isinstance(error, KeyboardInterrupt | SystemExit | GeneratorExit):
        raise error
    failures = getattr(error, "failures", None)  # DCP's CheckpointException: each rank's own error
    if isinstance(failures, dict) and failures:
        rank, (cause, _) = sorted(failures.items(), key=lambda item: item[0])[0]
        return f"loading failed on rank {rank}: {type(cause).__name__}: {_first_line(cause)}"
    return f"loading failed: {type(error).__name__}: {_first_line(error)}"


@dataclass
class LoadedCheckpoint:
    """The checkpoint :meth:`CheckpointManager.load` loaded, and what it skipped on the way."""

    path: Path
    step: int
    manifest: dict
    #: The app-state keys it held (and loaded): a per-rank key of another world size may be missing.
    keys: set[str] = field(default_factory=set)
    skipped: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------- manager
class CheckpointManager:
    """Saves, prunes and finds checkpoints under ``directory`` (``RUN/checkpoints``).

    Collective: every rank calls :meth:`save` and :meth:`load` with the same step; rank 0 does the
    renames and the pruning. ``report`` receives messages for the user (rank 0's are printed)."""

    def __init__(self, directory: str | Path, keep_last: int, report: Callable[[str], None] = print):
        self.directory = Path(directory)
        self.keep_last = int(keep_last)
        self.report = report

    @property
    def _distributed(self) -> bool:
        return dist.is_available() and dist.is_initialized()

    @property
    def _rank(self) -> int:
        return dist.get_rank() if self._distributed else 0

    def _barrier(self) -> None:
        if self._distributed:
            dist.barrier()

    def _broadcast(self, value: Any) -> Any:
        if not self._distributed:
            return value
        box = [value]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    # -- listing --------------------------------------------------------------------------
    def step_dirs(self) -> list[tuple[int, Path]]:
        """Renamed checkpoint directories, newest first."""
        if not self.directory.is_dir():
            return []
        found = []
        for entry in self.directory.iterdir():
            match = STEP_DIR.match(entry.name)
            if match and entry.is_dir():
                found.append((int(match.group(1)), entry))
        return sorted(found, reverse=True)

    def latest_pointer(self) -> str | None:
        try:
            return (self.directory / LATEST).read_text(encoding="utf-8").strip() or None
        except OSError:
            return None

    # -- saving ---------------------------------------------------------------------------
    def save(self, step: int, app_state: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> Path:
        """Writes ``app_state`` as checkpoint ``step``; returns its final directory. ``extra`` goes
        into checkpoint.json (e.g. the world size or the config). A checkpoint that cannot be
        written for want of space (on any rank) raises :class:`CheckpointError` on every rank,
        saying so, with its half-written directory removed and the checkpoints before it as they
        were; so does one whose checkpoint.json or rename fails on rank 0."""
        final = self.directory / step_dir_name(step)
        temporary = self.directory / f"{TEMPORARY_PREFIX}{final.name}"
        if self._rank == 0:
            self.directory.mkdir(parents=True, exist_ok=True)
            if temporary.exists():  # left by a run killed while writing this step
                shutil.rmtree(temporary)
        self._barrier()
        try:
            with _single_process_quiet():
                dcp.save(dict(app_state), checkpoint_id=str(temporary), no_dist=not self._distributed)
        except BaseException as e:  # DCP's CheckpointException: every rank gets every rank's error
            # Rank 0 judges (its disk, before anything is removed), so every rank does the same.
            reason = self._broadcast(no_space_reason(e, self.directory) if self._rank == 0 else None)
            if reason is None:
                raise
            raise CheckpointError(self._broadcast(self._not_written(final, temporary, reason, space=True)
                                                  if self._rank == 0 else None)) from e
        self._barrier()  # every rank's files are on disk (DCP's writer syncs them)
        digests = self._file_digests(temporary)
        problem = None
        if self._rank == 0:
            try:
                self._complete(step, final, temporary, digests, extra)
            except OSError as e:  # a full disk (DiskFullError from write_text), or another file error
                reason = no_space_reason(e, self.directory)
                problem = self._not_written(final, temporary, reason or _error_line(e), space=reason is not None)
        # Every rank stops if rank 0 could not finish it (the broadcast is the barrier too).
        problem = self._broadcast(problem)
        if problem is not None:
            raise CheckpointError(problem)
        return final

    def _complete(self, step: int, final: Path, temporary: Path, digests: dict[str, str],
                  extra: Mapping[str, Any] | None) -> None:
        """Rank 0: checkpoint.json, the rename, the ``latest`` pointer, the pruning."""
        files = {p.name: p.stat().st_size for p in sorted(temporary.iterdir()) if p.is_file()}
        manifest = {"format": FORMAT, "version": VERSION, "step": step, "files": files, CHECKSUM: digests,
                    **(extra or {})}
        write_text(temporary / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        if final.exists():
            problem = checkpoint_problem(final)
            why = f" (it was unusable: {problem})" if problem else ""
            self.report(f"replacing checkpoint {final.name}{why}")
            shutil.rmtree(final)
        temporary.replace(final)
        fsync_dir(self.directory)
        write_text(self.directory / LATEST, final.name + "\n")
        self._prune(keep=final)

    def _not_written(self, final: Path, temporary: Path, reason: str, space: bool) -> str:
        """Rank 0: why checkpoint ``final`` is not there (``reason``; ``space``: a full disk) and
        what is; removes what it left."""
        fix = "free space there" if space else "fix that"
        written = _tree_size(temporary)
        shutil.rmtree(temporary, ignore_errors=True)
        if final.is_dir() and checkpoint_problem(final) is None:  # renamed; only ``latest`` failed
            return (f"checkpoint {final} is complete, but {self.directory / LATEST} could not be written "
                    f"({reason}); resume takes the newest complete checkpoint, this one; {fix}")
        earlier = [path for _, path in self.step_dirs() if path != final and checkpoint_problem(path) is None]
        if space:
            needed = _tree_size(earlier[0]) if earlier else None
            known = f" (the size of {earlier[0].name})" if earlier else ""
            report = space_report(reason, self.directory, written, needed, known)
            what = f"checkpoint {final.name} could not be written: {report}"
        else:
            what = f"checkpoint {final.name} could not be written in {self.directory}: {reason}"
        before = (f"the checkpoints before it are as they were (the newest complete: {earlier[0].name})" if earlier
                  else "there is no earlier checkpoint")
        return f"{what}; its half-written {temporary.name} is removed and {before}; {fix}"

    def _file_digests(self, directory: Path) -> dict[str, str]:
        """Every file's SHA-256, the files dealt round-robin to the ranks (each reads its share once)."""
        names = sorted(p.name for p in directory.iterdir() if p.is_file()) if self._rank == 0 else None
        names = self._broadcast(names)
        world = dist.get_world_size() if self._distributed else 1
        mine = _digests(directory, names[self._rank::world])
        if not self._distributed:
            return mine
        gathered: list[dict[str, str]] = [{} for _ in range(world)]
        dist.all_gather_object(gathered, mine)
        return {name: digest for share in gathered for name, digest in sorted(share.items())}

    def _prune(self, keep: Path) -> None:
        for _, path in self.step_dirs()[self.keep_last:]:
            if path != keep:
                shutil.rmtree(path, ignore_errors=True)
        for entry in self.directory.iterdir():
            if entry.name.startswith(TEMPORARY_PREFIX) and entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)  # half-written by an interrupted run

    # -- loading --------------------------------------------------------------------------
    def candidates(self) -> tuple[list[tuple[int, Path]], list[str]]:
        """Complete checkpoints, newest first, and a line for each directory that is not one."""
        notes = []
        if self.directory.is_dir():
            for entry in sorted(self.directory.iterdir()):
                if entry.name.startswith(TEMPORARY_PREFIX) and entry.is_dir():
                    notes.append(f"ignoring {entry.name}: half-written (a run stopped while writing it)")
        usable = []
        for step, path in self.step_dirs():
            problem = checkpoint_problem(path)
            if problem:
                notes.append(f"skipping checkpoint {path.name}: {problem}")
            else:
                usable.append((step, path))
        pointer = self.latest_pointer()
        newest = usable[0][1].name if usable else None
        if pointer is not None and pointer != newest:
            if not (self.directory / pointer).is_dir():
                notes.append(f"{LATEST} names {pointer}, which does not exist")
            elif newest is not None:
                notes.append(f"{LATEST} names {pointer}; using the newest complete checkpoint, {newest}")
        elif pointer is None and usable:
            notes.append(f"no {LATEST} pointer (stopped before writing it); using the newest complete checkpoint")
        return usable, notes

    def load(self, app_state: Mapping[str, Any]) -> LoadedCheckpoint | None:
        """Loads the newest usable checkpoint into ``app_state`` (in place); None when there is
        none at all. Keys of ``app_state`` the checkpoint lacks (another world size's per-rank
        keys) are left as they are (:func:`saved_keys` lists what it has). Raises
        :class:`CheckpointError` when checkpoint directories exist but none loads."""
        # Rank 0 decides, so every rank loads the same one even if the file system is slow to agree.
        usable, notes = self._broadcast(self.candidates() if self._rank == 0 else None)
        if not usable:
            if notes:
                raise CheckpointError(f"no usable checkpoint in {self.directory}:\n  " + "\n  ".join(notes))
            return None
        skipped = list(notes)
        for step, path in usable:
            damage = self._broadcast(checkpoint_damage(path) if self._rank == 0 else None)
            if damage is not None:
                skipped.append(f"skipping checkpoint {path.name}: {damage}")
                continue
            keys = saved_keys(path)
            state = {key: value for key, value in app_state.items() if key in keys}
            try:
                with _single_process_quiet():
                    dcp.load(state, checkpoint_id=str(path), no_dist=not self._distributed)
            except BaseException as e:  # DCP gathers every rank's error, so all ranks skip it together
                skipped.append(f"skipping checkpoint {path.name}: {load_failure(e)}")
                continue
            return LoadedCheckpoint(path=path, step=step, manifest=_read_manifest(path), keys=keys, skipped=skipped)
        raise CheckpointError(f"no checkpoint in {self.directory} loads:\n  " + "\n  ".join(skipped))


# ------------------------------------------------------------------------------- model weights
#: The app-state key training saves the model (and optimizer) under (``fnav_train.train.state``).
WEIGHTS_KEY = "weights"


class _ModelWeights(Stateful):
    """The model's part of the training app state (``weights.model.*``), restricted to the
    tensors the checkpoint holds; the optimizer's part is not read."""

    def __init__(self, model: nn.Module, keys: set[str]):
        self.model, self.keys = model, keys
        self.options = StateDictOptions(ignore_frozen_params=False, strict=False)

    def state_dict(self) -> dict[str, Any]:
        state = get_model_state_dict(self.model, options=self.options)
        return {"model": {key: value for key, value in state.items() if key in self.keys}}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        set_model_state_dict(self.model, state_dict["model"], options=self.options)


def _saved_model_shapes(path: Path) -> dict[str, tuple[int, ...] | None]:
    """FQN -> shape of the model tensors in checkpoint ``path`` (``weights.model.<fqn>`` in DCP's
    flattened metadata; None for an entry that is not a tensor)."""
    metadata = dcp.FileSystemReader(str(path)).read_metadata()
    prefix = f"{WEIGHTS_KEY}.model."
    return {name[len(prefix):]: (tuple(entry.size) if hasattr(entry, "size") else None)
            for name, entry in metadata.state_dict_metadata.items() if name.startswith(prefix)}


def load_checkpoint_weights(model: nn.Module, path: Path) -> tuple[int, int]:
    """Loads checkpoint ``path``'s model tensors into ``model``; (tensors loaded, frozen tensors
    kept from the build). Raises :class:`CheckpointError` naming the checkpoint (and the file,
    when one's bytes changed after it was written)."""
    damage = checkpoint_damage(path)
    if damage is not None:
        raise CheckpointError(damage)  # it names the file
    shapes = _saved_model_shapes(path)
    saved = set(shapes)
    if not saved:
        raise CheckpointError(f"checkpoint {path} holds no model weights ({WEIGHTS_KEY}.model.*)")
    state = get_model_state_dict(model, options=StateDictOptions(ignore_frozen_params=False))
    trainable = set(get_model_state_dict(model, options=StateDictOptions(ignore_frozen_params=True)))
    missing = sorted(trainable - saved)
    if missing:
        raise CheckpointError(f"checkpoint {path} does not fit the model of the run's config: {len(missing)} "
                              f"trained tensors are missing, e.g. {missing[:3]}")
    unknown = sorted(saved - set(state))
    if unknown:
        raise CheckpointError(f"checkpoint {path} holds tensors the model of the run's config does not have: "
                              f"{len(unknown)}, e.g. {unknown[:3]}")
    resized = [f"{key} {list(shapes[key])} vs {list(state[key].shape)}" for key in sorted(saved)
               if shapes[key] is not None and tuple(state[key].shape) != shapes[key]]
    if resized:
        raise CheckpointError(f"checkpoint {path} does not fit the model of the run's config: {len(resized)} tensors "
                              f"have other shapes (checkpoint vs model), e.g. {'; '.join(resized[:3])} (another "
                              "vocabulary or model size?)")
    with _single_process_quiet():
        dcp.load({WEIGHTS_KEY: _ModelWeights(model, saved)}, checkpoint_id=str(path), no_dist=True)
    return len(saved), len(set(state) - saved)


@contextlib.contextmanager
def _single_process_quiet():
    """DCP warns on every call without a process group; one process is a supported case here."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        yield


def saved_keys(path: Path) -> set[str]:
    """Top-level keys of the app state saved in the checkpoint (``model``'s FQNs count as ``model``)."""
    metadata = dcp.FileSystemReader(str(path)).read_metadata()
    return {name.split(".", 1)[0] for name in metadata.state_dict_metadata}


def _tree_size(path: Path) -> int:
    """The bytes of the files under ``path`` (0 when it is gone)."""
    return sum(entry.stat().st_size for entry in path.rglob("*") if entry.is_file()) if path.is_dir() else 0


def _error_line(error: OSError) -> str:
    where = f" ({error.filename})" if error.filename else ""
    return f"{type(error).__name__}: {error.strerror or error}{where}"


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else repr(error)
