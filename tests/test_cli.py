"""The `fnav-data` command line: build-shards, inspect (--json, --sample), verify, export, help."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zlib

import pytest

from fnav_data.cli import main
from fnav_helpers import build, chat_spec, file_bytes, no_manifest, streamvln_spec, vlnce_spec


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def cli_build(capsys, out, *specs, extra=()):
    argv = ["build-shards", "-q", "--out", out, *extra]
    for s in specs:
        argv += ["--source", s]
    return run(capsys, *argv)


def test_build_inspect_verify_and_export(tmp_path, capsys, tiny_vlnce, tiny_streamvln, tiny_chat):
    out = tmp_path / "ds"
    code, text, _ = cli_build(capsys, out, vlnce_spec(tiny_vlnce), streamvln_spec(tiny_streamvln),
                              chat_spec(tiny_chat, name="chat", prefix="chat/"),
                              extra=["--workers", "2"])
    assert code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    c = manifest["counts"]
    assert f"{c['episodes']} episodes, {c['samples']} samples, {c['frames']} frames" in text

    code, text, _ = run(capsys, "inspect", out)
    assert code == 0
    for word in ("episodes", "samples", "frames", "actions:", "MOVE_FORWARD", "episode length", "shard-00000.mcap",
                 "val_seen", "chat"):
        assert word in text, word

    code, text, _ = run(capsys, "inspect", out, "--json")
    info = json.loads(text)
    assert info["counts"] == c
    assert sum(info["actions"].values()) == c["samples"]
    assert info["actions"]["STOP"] == c["episodes"]
    assert info["episode_length"]["min"] >= 1 and info["episode_length"]["max"] >= info["episode_length"]["min"]
    assert [s["name"] for s in info["sources"]] == ["val_seen", "R2R", "chat"]

    code, text, _ = run(capsys, "verify", out)
    assert code == 0 and text.startswith("ok:")

    code, text, _ = run(capsys, "export", out, tmp_path / "out.json", "--format", "futurenav-json", "-q")
    assert code == 0 and f"wrote {c['samples']} records" in text
    assert len(json.loads((tmp_path / "out.json").read_text())) == c["samples"]


def test_inspect_sample_prints_chat_text_and_frames(sample, capsys):
    code, text, _ = run(capsys, "inspect", sample.out, "--sample", 10)
    assert code == 0
    assert text.startswith("sample 10: ")
    assert "--- human" in text and "--- gpt" in text and "<image>" in text and "frames:" in text
    code, text, _ = run(capsys, "inspect", sample.out, "--sample", 10, "--json")
    s = json.loads(text)
    assert s["index"] == 10 and {"id", "images", "conversations", "frame_ids"} <= set(s)


def test_verify_exits_1_naming_the_shard_after_a_corrupted_byte(tmp_path, capsys, tiny_vlnce):
    out, manifest = build(tmp_path, vlnce_spec(tiny_vlnce))
    shard = out / "shards" / manifest["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    code, _, err = run(capsys, "verify", "-q", out)
    assert code == 1
    assert "problem" in err and "shard-00000.mcap" in err and "CRC" in err


def test_verify_checks_chunk_crcs_even_when_the_manifest_checksum_is_updated(tmp_path, capsys, tiny_vlnce):
    out, manifest = build(tmp_path, vlnce_spec(tiny_vlnce))
    shard = out / "shards" / manifest["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    frame = file_bytes(tiny_vlnce.frames[tiny_vlnce.episode_ids[0]][1])
    data[bytes(data).index(frame) + 40] ^= 0xFF
    shard.write_bytes(bytes(data))
    doc = json.loads((out / "manifest.json").read_text())
    doc["shards"][0]["crc32"] = f"{zlib.crc32(bytes(data)):08x}"
    (out / "manifest.json").write_text(json.dumps(doc))
    code, text, err = run(capsys, "verify", "-q", "--json", out)
    assert code == 1
    problems = json.loads(text)["problems"]
    assert problems and "shard-00000.mcap" in problems[0]
    assert "crc" in problems[0].lower()


def test_verify_exits_1_on_a_missing_index_file(tmp_path, capsys, tiny_chat):
    out, _ = build(tmp_path, chat_spec(tiny_chat))
    os.remove(out / "index" / "history.bin")
    code, _, err = run(capsys, "verify", "-q", out)
    assert code == 1 and "history.bin" in err and "missing" in err


def test_existing_dataset_is_refused_without_overwrite(tmp_path, capsys, tiny_chat):
    out = tmp_path / "ds"
    assert cli_build(capsys, out, chat_spec(tiny_chat))[0] == 0
    code, _, err = cli_build(capsys, out, chat_spec(tiny_chat))
    assert code == 1 and "already holds a dataset" in err and "--overwrite" in err
    assert cli_build(capsys, out, chat_spec(tiny_chat), extra=["--overwrite"])[0] == 0


def test_bad_input_exits_1_naming_file_record_and_field(tmp_path, capsys, tiny_streamvln):
    os.remove(tiny_streamvln.frames[tiny_streamvln.videos[0]][0])
    out = tmp_path / "ds"
    code, _, err = cli_build(capsys, out, streamvln_spec(tiny_streamvln))
    assert code == 1
    assert tiny_streamvln.annotations_path in err and "record id" in err and "field `actions`" in err
    assert "--on-error skip" in err
    assert no_manifest(out)


def test_on_error_skip_lists_skipped_episodes_in_build_and_inspect(tmp_path, capsys, tiny_streamvln):
    os.remove(tiny_streamvln.frames[tiny_streamvln.videos[0]][0])
    out = tmp_path / "ds"
    code, text, _ = cli_build(capsys, out, streamvln_spec(tiny_streamvln), extra=["--on-error", "skip"])
    assert code == 0 and "skipped 1 episode(s)" in text
    code, text, _ = run(capsys, "inspect", out)
    assert "skipped (1):" in text and "[frame_count_mismatch]" in text
    info = json.loads(run(capsys, "inspect", out, "--json")[1])
    assert [s["problem"] for s in info["skipped"]] == ["frame_count_mismatch"]
    assert info["sources"][0]["skipped"] == 1


def test_inspect_of_a_non_dataset_exits_1(tmp_path, capsys):
    code, _, err = run(capsys, "inspect", tmp_path)
    assert code == 1 and "not an fnav dataset" in err


def test_help_lists_commands_and_examples(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for command in ("build-shards", "inspect", "verify", "export"):
        assert command in text
    with pytest.raises(SystemExit) as exit_:
        main(["build-shards", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "--on-error" in text and "vlnce:" in text


def test_module_entry_point_runs(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fnav_data", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "build-shards" in proc.stdout
