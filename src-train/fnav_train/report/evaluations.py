"""The closed-loop evaluations a run holds: every ``RUN/eval/closed_loop/NAME/`` with a
``summary.json`` (what ``fnav-train eval --world`` writes, :mod:`fnav_train.evaluate.world`): each
agent's summary, its per-episode records, and the table as ``table.md`` prints it."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fnav_train.errors import FnavTrainError
from fnav_train.evaluate.closed_loop import SUMMARY_FILE
from fnav_train.evaluate.metrics import format_metrics_table
from fnav_train.evaluate.world import agent_dir

#: Where a run's closed-loop evaluations are, relative to the run (``fnav-train eval --world``'s default).
CLOSED_LOOP_DIR = Path("eval") / "closed_loop"


class ReportError(FnavTrainError, RuntimeError):
    """A run's results that cannot be shown as they are: names the file or directory and why."""


@dataclass(frozen=True)
class EpisodeRecord:
    """One agent's episode: its record as the evaluation wrote it (``episode_id``, ``instruction``,
    ``actions``, ``trajectory``, ``metrics``) and the file it came from."""

    agent: str
    record: dict
    path: Path

    @property
    def solved(self) -> bool:
        return bool(self.record["metrics"]["success"])


@dataclass(frozen=True)
class Evaluation:
    """One closed-loop evaluation: ``name`` is its directory's (``val_unseen``,
    ``val_unseen-shuffled``, ...), ``summaries`` the agents' (``summary.json``), ``episodes`` each
    agent's records in episode-id order."""

    name: str
    directory: Path
    summaries: dict[str, dict]
    episodes: dict[str, list[EpisodeRecord]]


def read_evaluations(run: Path, names: Sequence[str] | None = None) -> list[Evaluation]:
    """The run's evaluations (those named, in that order; default: all, by name)."""
    base = Path(run) / CLOSED_LOOP_DIR
    found = sorted(path.parent.name for path in base.glob(f"*/{SUMMARY_FILE}"))
    if names:
        missing = [name for name in names if name not in found]
        if missing:
            raise ReportError(f"{base / missing[0]}: no closed-loop evaluation there (no {SUMMARY_FILE}); "
                              f"{run} has {found or 'none'}")
        found = list(dict.fromkeys(names))
    return [_read_evaluation(base / name) for name in found]


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ReportError(f"{path}: unreadable ({e})") from None
    if not isinstance(value, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def _episode_order(record: EpisodeRecord) -> tuple:
    episode_id = record.record["episode_id"]
    return (0, episode_id, "") if isinstance(episode_id, int) else (1, 0, str(episode_id))


def _read_evaluation(directory: Path) -> Evaluation:
    summaries = _read_json(directory / SUMMARY_FILE)
    episodes = {}
    for label, summary in summaries.items():
        folder = agent_dir(directory, label)
        records = []
        for path in sorted(folder.glob("*.json")):
            if path.name == SUMMARY_FILE:
                continue
            record = _read_json(path)
            missing = [key for key in ("episode_id", "instruction", "actions", "trajectory", "metrics")
                       if key not in record]
            if missing:
                raise ReportError(f"{path}: not an episode record of a closed-loop evaluation (no {missing})")
            records.append(EpisodeRecord(label, record, path))
        if len(records) != summary.get("episodes"):
            # A rerun with fewer --episodes into the same directory leaves the others' records.
            raise ReportError(f"{folder}: {len(records)} episode records, but {directory / SUMMARY_FILE} covers "
                              f"{summary.get('episodes')} episodes of {label!r}; evaluate again into an empty --out")
        episodes[label] = sorted(records, key=_episode_order)
    return Evaluation(directory.name, directory, summaries, episodes)


def metrics_table(summaries: dict[str, dict]) -> tuple[list[str], list[list[str]]]:
    """The header and rows of ``table.md`` (:func:`fnav_train.evaluate.metrics.format_metrics_table`,
    its figures as it formats them), one row per agent, the label first."""
    labels = list(summaries)
    # Numbered stand-ins keep a label's own characters (a "|") out of the Markdown the cells are read from.
    lines = format_metrics_table({str(k): summaries[label] for k, label in enumerate(labels)}).splitlines()
    header, *rows = [[cell.strip() for cell in line.strip()[1:-1].split("|")] for line in lines[:1] + lines[2:]]
    return ["agent", *header[1:]], [[labels[int(row[0])], *row[1:]] for row in rows]
