"""`fnav-data view`, looked at in a real browser (headless Chromium, tests/browser.py): the page of a
small dataset loads from the file system with no console error and no request elsewhere, every
card shows its episode's frames and steps, every step's prompt is the loader's tokens, the source
filter shows exactly that source's episodes, and a damaged shard is an error on the page and in
the exit status."""

from __future__ import annotations

import shutil

import pytest

import fnav_data
from browser import load, screenshot, visible
from fnav_data import cli, synthetic
from fnav_data.features import encode_features, encoders
from fnav_data.loader import FutureNavDataset
from fnav_helpers import SIZE, build, needs_qwen_tokenizer, qwen_tokenizer_json, streamvln_spec, vlnce_spec

pytestmark = needs_qwen_tokenizer


@pytest.fixture(scope="module")
def viewed(tmp_path_factory):
    """A dataset of two sources with a 64-d target cache, and its page."""
    root = tmp_path_factory.mktemp("view")
    r2r = synthetic.write_vlnce(root / "r2r", n_episodes=2, size=SIZE, seed=11, episode_len=(5, 11))
    svln = synthetic.write_streamvln(root / "svln", n_videos=1, instructions_per_video=2, size=SIZE, seed=12,
                                     episode_len=(5, 11))
    out, _ = build(root, vlnce_spec(r2r, name="r2r"), streamvln_spec(svln, name="svln"))
    encode_features(out, encoders.RandomPatchProjection(dim=64), name="targets")
    page = root / "page"
    assert cli.main(["view", str(out), "--tokenizer", str(qwen_tokenizer_json()), "--out", str(page)]) == 0
    return out, page / "index.html"


def test_the_view_loads_with_no_console_error_and_no_request_off_the_file_system(viewed, browser, tmp_path):
    _, page = viewed
    errors, requested = load(browser, page)
    assert errors == []
    assert requested and all(url.startswith("file://") for url in requested), requested
    assert page.as_uri() in requested and any("/images/" in url for url in requested)
    browser.execute_script("document.getElementById('episodes').scrollIntoView();"
                           "document.querySelector('.card details').open = true;")  # one prompt's tokens
    assert screenshot(browser, tmp_path, "view.png", docs=True).stat().st_size > 0


def test_each_card_shows_its_episodes_frames_and_steps(viewed, browser):
    out, page = viewed
    load(browser, page)
    ds = fnav_data.open_dataset(out)
    cards = browser.find_elements("css selector", ".card")
    assert len(cards) == ds.num_episodes
    for card, episode in zip(cards, ds.episodes()):
        assert card.get_attribute("data-episode") == str(episode["episode_id"])
        labels = [ds.sample(j, frames=False, record=False)["label"]
                  for j in range(episode["first_sample"], episode["first_sample"] + episode["num_samples"])]
        captions = [c.get_attribute("textContent") for c in card.find_elements("css selector", ".frame figcaption")]
        assert len(captions) == episode["num_frames"] and captions == labels  # one sample per frame here
        assert len(card.find_elements("css selector", "table tbody tr")) == episode["num_samples"]
        assert card.find_element("css selector", ".instruction").get_attribute("textContent") == episode["instruction"]


def test_every_prompt_is_the_loaders_tokens(viewed, browser):
    out, page = viewed
    load(browser, page)
    loader = FutureNavDataset(out, str(qwen_tokenizer_json()), features="targets", shared_slots=0)
    shown = browser.execute_script("""
        return Array.prototype.map.call(document.querySelectorAll('.tokens'), function (box) {
          var ids = [], answer = [];
          box.querySelectorAll('span').forEach(function (span) {
            if (span.dataset.count) { for (var k = 0; k < +span.dataset.count; k++) ids.push('pad'); }
            else { ids.push(+span.dataset.id); if (span.classList.contains('label')) answer.push(+span.dataset.id); }
          });
          return [ids, answer];
        });""")
    assert len(shown) == len(loader)
    pad = loader.chat.image_pad_id
    for j, (ids, answer) in enumerate(shown):
        batch = loader[j]
        length = int(batch["attention_mask"][0].sum())
        assert [pad if t == "pad" else t for t in ids] == batch["input_ids"][0][:length].tolist(), f"sample {j}"
        labels = batch["labels"][0][:length]
        assert answer == labels[labels != -100].tolist()


def test_the_source_filter_shows_exactly_that_sources_episodes(viewed, browser):
    from selenium.webdriver.support.ui import Select

    out, page = viewed
    load(browser, page)
    by_source = {}
    for episode in fnav_data.open_dataset(out).episodes():
        by_source.setdefault(episode["source"], set()).add(str(episode["episode_id"]))
    assert set(by_source) == {"r2r", "svln"}
    source = Select(browser.find_element("css selector", 'select[data-filter="source"]'))
    for name, ids in by_source.items():
        source.select_by_value(name)
        assert {card.get_attribute("data-episode") for card in visible(browser, ".card")} == ids


def test_a_damaged_shard_is_an_error_on_the_page_and_in_the_exit_status(viewed, browser, tmp_path, capsys):
    copy = tmp_path / "ds"
    shutil.copytree(viewed[0], copy)
    ds = fnav_data.open_dataset(copy)
    shard = copy / "shards" / ds.manifest["shards"][0]["file"]
    frame = ds.episode(1)["first_frame"] + 2
    data = bytearray(shard.read_bytes())
    data[bytes(data).index(ds.frame(frame)) + 40] ^= 0x04  # one bit of the episode's third frame
    shard.write_bytes(bytes(data))
    page = tmp_path / "page"
    assert cli.main(["view", str(copy), "--tokenizer", str(qwen_tokenizer_json()), "--out", str(page)]) == 1
    err = capsys.readouterr().err
    assert str(shard) in err and f"frame {frame}" in err and "fnav-data verify" in err
    errors, _ = load(browser, page / "index.html")
    assert errors == []
    damaged = [card for card in browser.find_elements("css selector", ".card")
               if card.get_attribute("data-state") == "damaged"]
    assert len(damaged) == 1 and str(shard) in damaged[0].find_element("css selector", ".problem").text
    assert str(shard) in browser.find_element("id", "problems").text
    readable = browser.find_elements("css selector", '.card[data-state="ok"]')
    assert len(readable) == ds.num_episodes - 1
    assert all(card.find_elements("css selector", ".frame") for card in readable)


def test_named_episodes_are_shown_in_that_order_and_an_unknown_one_is_refused(viewed, tmp_path, capsys):
    out, _ = viewed
    ids = [str(episode["episode_id"]) for episode in fnav_data.open_dataset(out).episodes()]
    page = tmp_path / "page"
    base = ["view", str(out), "--tokenizer", str(qwen_tokenizer_json()), "--out", str(page)]
    assert cli.main([*base, "--episode", ids[2], "--episode", ids[0]]) == 0
    text = (page / "index.html").read_text()
    assert text.count('class="card"') == 2 and text.index(f'data-episode="{ids[2]}"') < text.index(
        f'data-episode="{ids[0]}"')
    capsys.readouterr()
    assert cli.main([*base, "--episode", "no-such-episode"]) == 1
    assert "no episode 'no-such-episode'" in capsys.readouterr().err


def test_an_out_directory_holding_other_files_is_refused_and_left_alone(viewed, tmp_path, capsys):
    out, _ = viewed
    kept = tmp_path / "notes.txt"
    kept.write_text("mine")
    assert cli.main(["view", str(out), "--tokenizer", str(qwen_tokenizer_json()), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"--out: {tmp_path} holds ['notes.txt']" in err
    assert kept.read_text() == "mine" and not (tmp_path / "index.html").exists()
