"""The text cache (``fnav-data tokenize``): a loader over a dataset with one gives exactly the
batches it gives without, and never parses ``tokenizer.json`` for them; a cache written for
another tokenizer file, other prompt options or another instruction is not used."""

from __future__ import annotations

import shutil

import pytest
import torch

import fnav_data
from fnav_data import synthetic
from fnav_data.cli import main
from fnav_data.text import ChatTokenizer, write_text_cache
from fnav_data.loader import FutureNavDataset, make_dataloader
from fnav_helpers import build, needs_qwen_tokenizer, qwen_tokenizer_json, streamvln_spec

TOKENIZER = qwen_tokenizer_json()
pytestmark = needs_qwen_tokenizer


@pytest.fixture
def dataset(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=2, instructions_per_video=3, size=(64, 48), seed=5,
                                   episode_len=(3, 7))
    out, _ = build(tmp_path, streamvln_spec(fx))
    return out


def batches(data, workers=0):
    return list(make_dataloader(data, batch_size=3, num_workers=workers, seed=1, shuffle=False))


def same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert list(x) == list(y)
        for k in x:
            assert torch.equal(x[k], y[k]), k


def test_a_text_cache_gives_the_same_batches_without_parsing_the_tokenizer(dataset):
    expected = batches(FutureNavDataset(dataset, ChatTokenizer(str(TOKENIZER)), vggt_width=56))
    write_text_cache(dataset, TOKENIZER)
    data = FutureNavDataset(dataset, str(TOKENIZER), vggt_width=56)
    assert data.chat._text_cache is not None
    same(batches(data), expected)
    assert data.chat._tokenizer is None, "the tokenizer file was parsed"
    same(batches(data, workers=2), expected)  # forked workers take the cache with them
    assert data.chat._tokenizer is None


def test_a_cache_for_other_options_a_changed_instruction_or_another_tokenizer_file_is_not_used(dataset, tmp_path):
    write_text_cache(dataset, TOKENIZER)
    template = "Go where this says: {instruction}"
    other = FutureNavDataset(dataset, str(TOKENIZER), vggt_width=56, user_template=template)
    assert other.chat._text_cache is None
    same(batches(other), batches(FutureNavDataset(dataset, ChatTokenizer(str(TOKENIZER), user_template=template),
                                                  vggt_width=56)))
    # An instruction the cache does not hold for that episode: the tokenizer's ids.
    chat, plain = ChatTokenizer(str(TOKENIZER), dataset=dataset), ChatTokenizer(str(TOKENIZER))
    assert chat._text_cache is not None
    got = chat.encode("turn left at the red door", [4, 4], "TURN_LEFT", instruction_key=0)
    want = plain.encode("turn left at the red door", [4, 4], "TURN_LEFT", instruction_key=0)
    assert all((got[k] == want[k]).all() for k in want)
    assert chat._tokenizer is not None
    # Another tokenizer file (here: the same JSON with one more byte) finds no cache.
    changed = tmp_path / "tokenizer.json"
    shutil.copyfile(TOKENIZER, changed)
    with open(changed, "a") as f:
        f.write("\n")
    assert ChatTokenizer(str(changed), dataset=dataset)._text_cache is None


def test_a_template_showing_the_step_has_no_text_cache_and_each_sample_names_its_step(dataset):
    template = "Step {step}. {instruction}"
    with pytest.raises(ValueError, match=r"one prompt per episode; a user template showing \{step\}"):
        write_text_cache(dataset, TOKENIZER, user_template=template)
    write_text_cache(dataset, TOKENIZER)  # the default template's cache is not this template's
    data = FutureNavDataset(dataset, str(TOKENIZER), vggt_width=56, user_template=template)
    assert data.chat._text_cache is None
    plain = ChatTokenizer(str(TOKENIZER))
    assert len({data.data.sample(index, frames=False)["step"] for index in range(len(data))}) > 3
    for index in range(len(data)):
        sample = data.data.sample(index, frames=False)
        text = plain.tokenizer.decode(data.__getitems__([index])["input_ids"][0].tolist())
        assert f"Step {sample['step']}. " in text, index


def test_fnav_data_tokenize_writes_the_cache_the_loader_finds(dataset, capsys):
    assert main(["tokenize", str(dataset), "--tokenizer", str(TOKENIZER), "--quiet"]) == 0
    assert "6 episodes' prompts" in capsys.readouterr().out
    assert FutureNavDataset(dataset, str(TOKENIZER)).chat._text_cache is not None
    assert main(["tokenize", str(dataset), "--tokenizer", str(TOKENIZER), "--no-system-prompt", "-q"]) == 0
    assert FutureNavDataset(dataset, str(TOKENIZER), system_prompt=None).chat._text_cache is not None


def test_a_damaged_text_cache_names_its_file_and_is_never_read_unchecked(dataset):
    root = write_text_cache(dataset, TOKENIZER)
    meta = (root / "meta.json").read_text()
    # A file that is not an array: at open, naming the file.
    offsets = (root / "user_offsets.npy").read_bytes()
    (root / "user_offsets.npy").write_bytes(b"not an array")
    with pytest.raises(fnav_data.CorruptDatasetError, match="text cache is damaged.*rerun fnav-data tokenize") as e:
        FutureNavDataset(dataset, str(TOKENIZER))
    assert (e.value.problem, e.value.file) == ("format", str(root / "user_offsets.npy"))
    (root / "user_offsets.npy").write_bytes(offsets)
    # A changed id in meta.json (still valid JSON): its checksum, at open.
    (root / "meta.json").write_text(meta.replace('"labels_from": ', '"labels_from": 1', 1))
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        FutureNavDataset(dataset, str(TOKENIZER))
    assert (e.value.problem, e.value.file) == ("checksum", str(root / "meta.json"))
    (root / "meta.json").write_text(meta)
    # A flipped bit in an episode's ids: refused when that entry is read, naming the episode.
    ids = bytearray((root / "user_ids.npy").read_bytes())
    ids[-1] ^= 0x01
    (root / "user_ids.npy").write_bytes(bytes(ids))
    data = FutureNavDataset(dataset, str(TOKENIZER), vggt_width=56)
    last = len(data) - 1
    with pytest.raises(fnav_data.CorruptDatasetError, match="ids do not match their digest") as e:
        data.__getitems__([last])
    assert (e.value.problem, e.value.file) == ("checksum", str(root / "user_ids.npy"))
