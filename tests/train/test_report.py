"""`fnav-train report`, looked at in a real browser (headless Chromium, tests/browser.py): the page
of a tiny run loads from the file system with no console error and no request elsewhere, its
tables say what summary.json says, its filters show exactly the episodes they name, every card
shows the frames the agent saw (the world's own pixels), and two runs stand side by side."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from browser import load, screenshot, visible
from fnav_data.world import WorldEnvironment, WorldOptions
from fnav_helpers import tiny_world_run
from fnav_train import cli
from fnav_train.actions import MOVE_FORWARD
from fnav_train.evaluate.world import FORWARD_LABEL, RANDOM_LABEL, evaluate_in_world
from fnav_train.report.evaluations import ReportError
from fnav_train.report.run_page import run_labels

SCRIPTED = "scripted"
#: table.md's columns and the summary.json figures they show (key, scale); the intervals apart.
COLUMNS = {"Episodes": ("episodes", 1), "TL (m)": ("path_length", 1), "NE (m)": ("distance_to_goal", 1),
           "OS (%)": ("oracle_success", 100), "SR (%)": ("success", 100), "SPL (%)": ("spl", 100),
           "nDTW (%)": ("ndtw", 100), "SDTW (%)": ("sdtw", 100), "Steps": ("steps_taken", 1)}
INTERVALS = {"SR 95% CI (%)": "success", "SPL 95% CI (%)": "spl"}


class HalfExpert:
    """The world expert's route on every other episode (solved), forward without a STOP on the
    others (failed): both outcomes in one agent."""

    def __init__(self, env: WorldEnvironment):
        self.plans = {episode.episode_id: list(episode.expert_actions) for episode in env.episodes()}
        self.order = sorted(self.plans)

    def reset(self, instruction, episode_id=None):
        self.plan = list(self.plans[episode_id]) if self.order.index(episode_id) % 2 == 0 else []

    def act(self, rgb):
        return self.plan.pop(0) if self.plan else MOVE_FORWARD


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """A tiny run closed-loop evaluated (FutureNav and the reference agents, and the half-expert),
    a second run beside it (naming its world in eval.world, so it has the learning curve too), and
    their reports: one of the run alone, one of both."""
    root = tmp_path_factory.mktemp("report")
    world, shards, run = tiny_world_run(
        root, WorldOptions(seed=5, train_houses=1, unseen_houses=1, episodes={"train": 3, "val_unseen": 3},
                           rooms=(1, 2), path_m=(2.0, 4.0)),
        history=5, config="smoke-cpu.yaml", settings=["data.num_workers=0", "logging.every=1"])
    other = root / "other" / "run"
    settings = [f"data.datasets=[{shards}]", f"model.spatial_weights={root / 'vggt-tiny.safetensors'}",
                "schedule.total_steps=2", "schedule.warmup_steps=1", "checkpoint.every=2", "model.init_seed=1",
                f"eval.world={world}", "eval.split=val_unseen", "eval.episodes=3", "eval.max_steps=12",
                "data.num_workers=0", "logging.tensorboard=false", "logging.progress_bar=false"]
    assert cli.main(["train", "--config", str(run / "config.yaml"), "--out", str(other),
                     *[part for setting in settings for part in ("--set", setting)]]) == 0
    for directory in (run, other):
        assert cli.main(["eval", str(directory), "--world", str(world), "--max-steps", "12", "--maps", "0"]) == 0
    expert = HalfExpert(WorldEnvironment(world, "val_unseen"))
    evaluate_in_world({SCRIPTED: expert}, world, "val_unseen", run / "eval" / "closed_loop" / SCRIPTED, max_steps=60,
                      maps=0, progress=False, parallel=1, report=lambda message: None)
    alone, both = root / "alone", root / "both"
    assert cli.main(["report", str(run), "--world", str(world), "--out", str(alone)]) == 0
    assert cli.main(["report", str(run), str(other), "--world", str(world), "--out", str(both)]) == 0
    return world, run, other, alone / "index.html", both / "index.html"


def records(run: Path) -> dict[tuple[str, str, str], dict]:
    """(evaluation, agent, episode id) -> the episode record, for every record the run holds."""
    found = {}
    for evaluation in (run / "eval" / "closed_loop").iterdir():
        for label in json.loads((evaluation / "summary.json").read_text()):
            for path in (evaluation / label.replace(" ", "-")).glob("[0-9]*.json"):
                record = json.loads(path.read_text())
                found[(evaluation.name, label, str(record["episode_id"]))] = record
    return found


def card_key(card) -> tuple[str, str, str]:
    return tuple(card.get_attribute(f"data-{name}") for name in ("evaluation", "agent", "episode"))


def test_the_report_loads_with_no_console_error_and_no_request_off_the_file_system(reported, browser, tmp_path):
    page = reported[3]
    errors, requested = load(browser, page)
    assert errors == []
    assert requested and all(url.startswith("file://") for url in requested), requested
    assert page.as_uri() in requested and any("/images/" in url for url in requested)
    browser.execute_script("document.getElementById('closed-loop').scrollIntoView()")
    assert screenshot(browser, tmp_path, "report.png", docs=True).stat().st_size > 0


def test_the_tables_figures_are_summary_json_s(reported, browser):
    _, run, _, page, _ = reported
    load(browser, page)
    checked, agents = 0, 0
    for evaluation in (run / "eval" / "closed_loop").iterdir():
        summaries = json.loads((evaluation / "summary.json").read_text())
        agents += len(summaries)
        table = browser.find_element("css selector", f'table[data-evaluation="{evaluation.name}"]')
        header = [th.text for th in table.find_elements("css selector", "th")]
        rows = {row.get_attribute("data-agent"): [td.text for td in row.find_elements("css selector", "td")]
                for row in table.find_elements("css selector", "tbody tr")}
        assert set(rows) == set(summaries)
        for agent, summary in summaries.items():
            assert rows[agent][0] == agent
            for title, text in zip(header[1:], rows[agent][1:]):
                if title in COLUMNS:
                    key, scale = COLUMNS[title]
                    shown, value = [float(text)], [summary[key] * scale]
                elif title in INTERVALS:
                    shown = [float(part) for part in text.split("-")]
                    value = [100 * bound for bound in summary["intervals"][INTERVALS[title]]]
                else:
                    assert title == "DTW" and text == summary["dtw_variant"]
                    continue
                decimals = len(text.split("-")[0].partition(".")[2])
                assert np.allclose(shown, value, rtol=0, atol=0.5 * 10.0 ** -decimals + 1e-9), (agent, title)
                checked += 1
    assert agents == 4 and checked == agents * (len(COLUMNS) + len(INTERVALS))


def test_the_failed_filter_shows_exactly_the_failed_episodes(reported, browser):
    from selenium.webdriver.support.ui import Select

    _, run, _, page, _ = reported
    load(browser, page)
    expected = {key: record["metrics"]["success"] == 1 for key, record in records(run).items()}
    assert any(expected.values()) and not all(expected.values()), "the fixture needs solved and failed episodes"
    outcome = Select(browser.find_element("css selector", 'select[data-filter="outcome"]'))
    for choice, solved in (("failed", False), ("solved", True)):
        outcome.select_by_value(choice)
        assert {card_key(card) for card in visible(browser, ".card")} == \
            {key for key, value in expected.items() if value == solved}
    outcome.select_by_value("")
    Select(browser.find_element("css selector", 'select[data-filter="agent"]')).select_by_value(SCRIPTED)
    assert {card_key(card)[1] for card in visible(browser, ".card")} == {SCRIPTED}
    Select(browser.find_element("css selector", "select[data-sort]")).select_by_value("-ne")
    distances = [float(card.get_attribute("data-ne")) for card in visible(browser, ".card")]
    assert distances == sorted(distances, reverse=True) and len(distances) == 3


def test_each_card_shows_the_frame_the_agent_saw_before_each_action(reported, browser):
    world, run, _, page, _ = reported
    load(browser, page)
    expected = records(run)
    cards = browser.find_elements("css selector", ".card")
    assert len(cards) == len(expected)
    for card in cards:
        record = expected[card_key(card)]
        captions = [c.get_attribute("textContent") for c in card.find_elements("css selector", ".frame figcaption")]
        assert len(captions) == record["metrics"]["steps_taken"] == len(record["actions"])
        assert captions == record["actions"]
    # The half-expert walks the expert's route, so it saw the world's own frames of that episode.
    solved = next(card for card in cards if card_key(card)[1] == SCRIPTED
                  and card.get_attribute("data-outcome") == "solved")
    episode = card_key(solved)[2]
    stored = sorted((world / "frames" / "val_unseen" / episode).glob("step_*.png"))
    frames = solved.find_elements("css selector", ".frame img")
    assert len(frames) == len(stored)
    sheet = np.asarray(Image.open(page.parent / frames[0].get_dom_attribute("src")))  # one sprite sheet a strip
    for img, path in zip(frames, stored):
        x, y = (-round(float(v.removesuffix("px"))) for v in img.value_of_css_property("object-position").split())
        width, height = int(img.get_attribute("width")), int(img.get_attribute("height"))
        truth = np.asarray(Image.open(path).convert("RGB"))
        factor = height // truth.shape[0]
        assert np.array_equal(sheet[y:y + height:factor, x:x + width:factor], truth), path.name


def test_two_runs_stand_side_by_side_and_each_card_says_which_solved_it(reported, browser, tmp_path):
    _, run, other, _, page = reported
    errors, requested = load(browser, page)
    assert errors == [] and all(url.startswith("file://") for url in requested)
    labels = run_labels([run, other])
    assert labels[1] == "other/run" and labels[0].endswith("/run")  # each named apart from the other
    tables = browser.find_elements("css selector", 'table[data-evaluation="val_unseen"]')
    assert [t.get_attribute("data-run") for t in tables] == labels
    card = browser.find_element("css selector", '.card[data-run="other/run"][data-evaluation="val_unseen"]')
    said = card.find_element("xpath", ".//p[starts-with(., 'solved by')]").text
    for who in (f"{labels[0]}: FutureNav step 2", "other/run: FutureNav step 2", RANDOM_LABEL, FORWARD_LABEL):
        assert who in said
    assert said.count(RANDOM_LABEL) == 1  # the reference agents are the same in both runs: named once
    screenshot(browser, tmp_path, "report-two-runs.png")


def test_a_record_the_world_does_not_replay_is_refused_naming_it(reported, tmp_path, capsys):
    world, run, *_ = reported
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("checkpoints"))
    record = sorted((copy / "eval" / "closed_loop" / SCRIPTED / SCRIPTED).glob("[0-9]*.json"))[0]
    changed = json.loads(record.read_text())
    changed["actions"][0] = "TURN_LEFT" if changed["actions"][0] != "TURN_LEFT" else "TURN_RIGHT"
    record.write_text(json.dumps(changed))
    assert cli.main(["report", str(copy), "--world", str(world), "--out", str(tmp_path / "page")]) == 1
    err = capsys.readouterr().err
    assert str(record) in err and "does not give its recorded positions" in err
    error = ReportError(err)
    assert str(pickle.loads(pickle.dumps(error))) == str(error)


def test_a_run_that_names_no_world_asks_for_one(reported, tmp_path, capsys):
    run = reported[1]
    assert cli.main(["report", str(run), "--out", str(tmp_path / "page")]) == 1
    assert "pass --world DIR" in capsys.readouterr().err


def test_the_world_is_the_runs_eval_world_unless_named(reported, browser, tmp_path):
    _, _, other, _, _ = reported
    assert any("closed_loop" in json.loads(line) for line in (other / "log.jsonl").read_text().splitlines())
    assert cli.main(["report", str(other), "--out", str(tmp_path / "page")]) == 0
    errors, _ = load(browser, tmp_path / "page" / "index.html")
    assert errors == [] and len(browser.find_elements("css selector", ".card")) == len(records(other))
