"""Hostile input, generated (``hypothesis``): valid VLN-CE files, LeRobot roots, ROS 2 bags, chat
JSONL and built shards are mutated, and every case must end in the valid result (identical, or
changed where the mutation is a valid edit) or a typed ``fnav_data`` error naming the file —
never a panic, a hang, a bare Python exception or a silent change under a checksum.

Each case runs under a hard timeout (``faulthandler``: a hang kills the run with a traceback
rather than stalling CI). Examples are derandomised and few (``FNAV_FUZZ_EXAMPLES``, default 12
per surface), so the suite stays fast and CI sees the same cases every run; set it higher to
search, and ``FNAV_FUZZ_COUNTS=FILE`` to write the outcome counts per surface (the issue notes'
table). A case that found a bug stays below as an ``@example``.
"""

from __future__ import annotations

import atexit
import faulthandler
import gzip
import hashlib
import json
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import fnav_data  # noqa: E402
from fnav_data import conventions, synthetic  # noqa: E402
from fnav_data.testing.lerobot import write_lerobot  # noqa: E402
from fnav_helpers import SIZE, build, chat_spec, vlnce_spec  # noqa: E402
from ros2_bags import write_bag  # noqa: E402

CASE_TIMEOUT_S = 60
# Derandomised unless FNAV_FUZZ_SEED is set (bench/bench_fuzz.py: a fresh seed, pytest's
# --hypothesis-seed), so CI sees the same cases every run.
FUZZ = settings(max_examples=int(os.environ.get("FNAV_FUZZ_EXAMPLES", "12")), deadline=None,
                derandomize="FNAV_FUZZ_SEED" not in os.environ, suppress_health_check=[HealthCheck.too_slow],
                database=None)
OUTCOMES: Counter = Counter()


@atexit.register
def _write_counts() -> None:
    if os.environ.get("FNAV_FUZZ_COUNTS") and OUTCOMES:
        path = Path(os.environ["FNAV_FUZZ_COUNTS"])
        counts: dict = json.loads(path.read_text()) if path.exists() else {}  # the checkpoints' may be there
        for (surface, outcome), n in sorted(OUTCOMES.items()):
            counts.setdefault(surface, {})[outcome] = n
        path.write_text(json.dumps(counts, indent=1))


def _fingerprint(out: Path, root: Path | None = None) -> str:
    """What a build gave: every episode's record (with the source folder ``root`` as ``<root>``,
    as a ROS 2 episode records its file) and every frame's bytes."""
    ds = fnav_data.open_dataset(out)
    records = json.dumps([ds.episode(i) for i in range(ds.num_episodes)], sort_keys=True, default=str)
    digest = hashlib.sha256((records if root is None else records.replace(str(root), "<root>")).encode())
    for frame in range(ds.num_frames):
        digest.update(ds.frame(frame))
    return digest.hexdigest()


def attempt(surface: str, files: list[Path], run) -> str | None:
    """Runs one case: its result (``run()``'s), or None for a typed error that names one of
    ``files`` (or a path under them). Anything else fails the test; a hang ends the process."""
    faulthandler.dump_traceback_later(CASE_TIMEOUT_S, exit=True, file=sys.__stderr__)
    try:
        result = run()
    except fnav_data.FnavError as error:
        named = [str(f) for f in files]
        fields = [str(getattr(error, name, "") or "") for name in ("file",)]
        assert any(n in str(error) or any(field.startswith(n) for field in fields) for n in named), \
            f"{surface}: {type(error).__name__} names none of {named}: {error}"
        OUTCOMES[surface, "typed error"] += 1
        return None
    except BaseException as error:  # a panic (PanicException), a bare KeyError, ...: the bug this suite hunts
        OUTCOMES[surface, "crash"] += 1
        pytest.fail(f"{surface}: {type(error).__module__}.{type(error).__name__}: {error}")
    finally:
        faulthandler.cancel_dump_traceback_later()
    return result


def record(surface: str, result: str | None, baseline: str, *, may_change: bool) -> None:
    """Counts a built result against the unmutated build; a change under a checksum is a bug."""
    if result is None:
        return
    if result == baseline:
        OUTCOMES[surface, "identical"] += 1
        return
    OUTCOMES[surface, "changed as expected" if may_change else "silent wrong"] += 1
    assert may_change, f"{surface}: a mutation under a checksum built a different dataset"


#: Written as the JSON number 1e400 by :func:`_dumps`: valid syntax that no float holds (Python's
#: json reads it as infinity; the core's typed parse refused it with a panic once).
OUT_OF_RANGE = "<the JSON number 1e400>"
# Values a hostile or broken writer puts in a JSON field.
HOSTILE_VALUES = st.sampled_from([None, -1, -5, 0, 2**70, 1e308, float("nan"), 2.5, "", "x" * 5000, "../../etc/passwd",
                                  [], {}, [[[]]], True, "\u0000", "\ud7ff\ue000", {"a": [1, {"b": None}]},
                                  OUT_OF_RANGE])


def _dumps(value) -> str:
    """``json.dumps``, with :data:`OUT_OF_RANGE` written as ``1e400``."""
    return json.dumps(value).replace(json.dumps(OUT_OF_RANGE), "1e400")


def _mutate_json(value, path: list[int], new, delete: bool):
    """``value`` with the node that ``path`` picks (indices into dict items / list elements) replaced or deleted."""
    if not path or not isinstance(value, (dict, list)) or not value:
        return new
    index = path[0] % len(value)
    if isinstance(value, dict):
        key = list(value)[index]
        if len(path) == 1 and delete:
            return {k: v for k, v in value.items() if k != key}
        return {**value, key: _mutate_json(value[key], path[1:], new, delete)}
    if len(path) == 1 and delete:
        return value[:index] + value[index + 1:]
    return [*value[:index], _mutate_json(value[index], path[1:], new, delete), *value[index + 1:]]


JSON_EDITS = st.tuples(st.lists(st.integers(0, 50), min_size=1, max_size=5), HOSTILE_VALUES, st.booleans())


def _flip(data: bytes, offset: int, xor: int) -> bytes:
    offset %= len(data)
    return data[:offset] + bytes([data[offset] ^ xor]) + data[offset + 1:]


BYTE_EDITS = st.tuples(st.sampled_from(["flip", "truncate"]), st.integers(0, 2**31), st.integers(1, 255))


def _byte_edit(data: bytes, edit) -> bytes:
    kind, offset, xor = edit
    return _flip(data, offset, xor) if kind == "flip" else data[: offset % len(data)]


# ----------------------------------------------------------------------------- VLN-CE
@pytest.fixture(scope="module")
def vlnce(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-vlnce")
    fx = synthetic.write_vlnce(root / "src", n_episodes=3, size=SIZE, episode_len=(3, 6), seed=2)
    out, _ = build(root, vlnce_spec(fx))
    return fx, out, _fingerprint(out)


@FUZZ
@given(edit=JSON_EDITS, target=st.sampled_from(["episodes", "gt"]))
@example(edit=([0, 0, 0], None, True), target="episodes")  # an episode without its first field
@example(edit=([0, 0, 0], OUT_OF_RANGE, False), target="episodes")  # a field of 1e400: a panic ("raw JSON parses")
def test_vlnce_json_fields_mutated(vlnce, edit, target):
    fx, _, baseline = vlnce
    path, new, delete = edit
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        episodes, gt = work / Path(fx.episodes_path).name, work / Path(fx.gt_path).name  # names name the source
        for src, dst in ((fx.episodes_path, episodes), (fx.gt_path, gt)):
            dst.write_bytes(Path(src).read_bytes())
        victim = episodes if target == "episodes" else gt
        value = json.loads(gzip.decompress(victim.read_bytes()))
        victim.write_bytes(gzip.compress(_dumps(_mutate_json(value, path, new, delete)).encode(), mtime=0))
        spec = conventions.source_spec("vlnce", episodes, gt=gt, frames=fx.frames_root)
        result = attempt("VLN-CE json.gz fields", [episodes, gt, Path(fx.frames_root)],
                         lambda: _fingerprint(build(work, spec)[0]))
        record("VLN-CE json.gz fields", result, baseline, may_change=True)


@FUZZ
@given(edit=BYTE_EDITS)
def test_vlnce_gzip_bytes_mutated(vlnce, edit):
    fx, _, baseline = vlnce
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        episodes = work / Path(fx.episodes_path).name
        episodes.write_bytes(_byte_edit(Path(fx.episodes_path).read_bytes(), edit))
        spec = conventions.source_spec("vlnce", episodes, gt=fx.gt_path, frames=fx.frames_root)
        result = attempt("VLN-CE json.gz bytes", [episodes], lambda: _fingerprint(build(work, spec)[0]))
        # gzip's CRC-32 covers the JSON; the header's time and OS bytes are not part of it.
        record("VLN-CE json.gz bytes", result, baseline, may_change=False)


# ----------------------------------------------------------------------------- LeRobot
@pytest.fixture(scope="module")
def lerobot(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-lerobot")
    fx = write_lerobot(root / "src", n_scenes=1, episodes_per_scene=2, instructions_per_episode=1, size=SIZE,
                       seed=3, episode_len=(3, 5))
    out, _ = build(root, conventions.source_spec("lerobot", fx.root))
    return fx, _fingerprint(out)


def _copy_tree(src: Path, dst: Path) -> None:
    import shutil

    shutil.copytree(src, dst, symlinks=True)


@FUZZ
@given(edit=JSON_EDITS, target=st.sampled_from(["meta/info.json", "meta/episodes.jsonl", "meta/tasks.jsonl"]))
def test_lerobot_metadata_mutated(lerobot, edit, target):
    fx, baseline = lerobot
    path, new, delete = edit
    with tempfile.TemporaryDirectory() as work:
        root = Path(work) / "src"
        _copy_tree(Path(fx.root), root)
        (scene,) = [p for p in root.iterdir() if p.is_dir()]
        victim = scene / target
        if not victim.exists():
            return
        if victim.suffix == ".jsonl":
            lines = [json.loads(line) for line in victim.read_text().splitlines() if line.strip()]
            lines = _mutate_json(lines, path, new, delete)
            victim.write_text("".join(_dumps(line) + "\n" for line in (lines if isinstance(lines, list)
                                                                              else [lines])))
        else:
            victim.write_text(_dumps(_mutate_json(json.loads(victim.read_text()), path, new, delete)))
        spec = conventions.source_spec("lerobot", root)
        result = attempt("LeRobot metadata", [root], lambda: _fingerprint(build(Path(work), spec)[0]))
        record("LeRobot metadata", result, baseline, may_change=True)


@FUZZ
@given(edit=BYTE_EDITS, which=st.integers(0, 2**16), kind=st.sampled_from(["parquet", "jpg"]))
def test_lerobot_tables_and_frames_mutated(lerobot, edit, which, kind):
    fx, baseline = lerobot
    with tempfile.TemporaryDirectory() as work:
        root = Path(work) / "src"
        _copy_tree(Path(fx.root), root)
        files = sorted(root.rglob(f"*.{kind}"))
        victim = files[which % len(files)]
        victim.write_bytes(_byte_edit(victim.read_bytes(), edit))
        spec = conventions.source_spec("lerobot", root)
        result = attempt(f"LeRobot {kind} bytes", [root], lambda: _fingerprint(build(Path(work), spec)[0]))
        # A flipped bit inside a JPEG's entropy-coded data is a valid, different picture (JPEG has
        # no checksum); a parquet page change may be a valid different value (no CRC written).
        record(f"LeRobot {kind} bytes", result, baseline, may_change=True)


# ----------------------------------------------------------------------------- ROS 2
@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-ros2")
    path = root / "walk.mcap"
    write_bag(path)
    out, _ = build(root, f"ros2:{path}")
    return path, _fingerprint(out, root)


@FUZZ
@given(edit=BYTE_EDITS)
@example(edit=("flip", 70, 255))  # the first chunk's opcode: its messages went missing, then a panic
@example(edit=("flip", 130, 255))  # inside its zstd frame: a garbage record length, allocated (abort)
def test_ros2_bag_bytes_mutated(bag, edit):
    path, baseline = bag
    with tempfile.TemporaryDirectory() as work:
        victim = Path(work) / "walk.mcap"
        victim.write_bytes(_byte_edit(path.read_bytes(), edit))
        result = attempt("ROS 2 MCAP bytes", [victim],
                         lambda: _fingerprint(build(Path(work), f"ros2:{victim}")[0], Path(work)))
        # Chunks carry a CRC of their records; a change outside them (an index, the summary) may
        # leave the episode as it was, or name the file.
        record("ROS 2 MCAP bytes", result, baseline, may_change=False)


# ----------------------------------------------------------------------------- chat JSONL
@pytest.fixture(scope="module")
def chat(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz-chat")
    fx = synthetic.write_chat(root / "src", n_episodes=2, jsonl=True, size=SIZE, episode_len=(3, 5), seed=5)
    out, _ = build(root, chat_spec(fx))
    return fx, _fingerprint(out)


@FUZZ
@given(edit=JSON_EDITS, line_edit=st.one_of(st.none(), BYTE_EDITS))
@example(edit=([0], None, False), line_edit=("truncate", 0, 1))  # an empty file: "nothing to build" named no file
@example(edit=([1, 2], OUT_OF_RANGE, False), line_edit=None)  # a record's field of 1e400
def test_chat_jsonl_mutated(chat, edit, line_edit):
    fx, baseline = chat
    path, new, delete = edit
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        _copy_tree(Path(fx.path).parent, work / "src")
        victim = work / "src" / Path(fx.path).name
        if line_edit is None:
            records = [json.loads(line) for line in Path(fx.path).read_text().splitlines() if line.strip()]
            mutated = _mutate_json(records, path, new, delete)
            victim.write_text("".join(_dumps(r) + "\n" for r in (mutated if isinstance(mutated, list)
                                                                      else [mutated])))
        else:
            victim.write_bytes(_byte_edit(Path(fx.path).read_bytes(), line_edit))
        spec = conventions.source_spec("chat", victim)
        result = attempt("chat JSONL", [work / "src"], lambda: _fingerprint(build(work, spec)[0]))
        record("chat JSONL", result, baseline, may_change=True)


# ----------------------------------------------------------------------------- shards
@FUZZ
@given(edit=BYTE_EDITS, which=st.integers(0, 2**16))
def test_shards_and_indexes_mutated(vlnce, edit, which):
    """A changed byte anywhere in a dataset is found by ``verify``; reading gives the stored
    values or a typed error, never different values."""
    _, out, baseline = vlnce
    with tempfile.TemporaryDirectory() as work:
        copy = Path(work) / "ds"
        _copy_tree(out, copy)
        files = sorted(p for p in copy.rglob("*") if p.is_file() and p.stat().st_size)
        victim = files[which % len(files)]
        original = victim.read_bytes()
        victim.write_bytes(_byte_edit(original, edit))
        if victim.read_bytes() == original:
            return

        def check():
            problems = fnav_data.verify(copy)["problems"]
            read = _fingerprint(copy)
            return problems, read

        outcome = attempt("shards and indexes", [copy], check)
        if outcome is not None:
            problems, read = outcome
            # Reading must not give different values unnoticed: verify names the damage then.
            assert read == baseline or problems, f"{victim.name}: read changed and verify found nothing"
            OUTCOMES["shards and indexes", "verify reports" if problems else "identical"] += 1
            assert problems or victim.name == "manifest.json", f"verify missed a change in {victim.name}"
