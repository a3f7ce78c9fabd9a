"""The run report (``fnav-train report``): one page (:mod:`fnav_data.pages.writer`) showing one or
several runs: each run's recipe in brief, its curves (:mod:`.curves`, the picture ``fnav-train
plot`` draws), the table of every closed-loop evaluation as ``table.md`` has it (runs side by
side), and one card per episode and agent: its top-down map, the instruction, the frames the
agent saw with the action it took under each (:mod:`.replay`), its metrics and which runs'
agents solved the same episode, with filters and sorting that work from the file system."""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fnav_data.errors import OptionError
from fnav_data.pages import Page, card, controls, esc, facts, table

from fnav_train.actions import ACTION_NAMES
from fnav_train.evaluate.world import FORWARD_LABEL, RANDOM_LABEL
from fnav_train.report.curves import plot_log, read_log
from fnav_train.report.evaluations import EpisodeRecord, Evaluation, ReportError, metrics_table, read_evaluations
from fnav_train.report.replay import WorldReplay

#: The reference agents, the same in every run of a world: "solved by" lists each once.
REFERENCE_AGENTS = (RANDOM_LABEL, FORWARD_LABEL)
#: The element holding the episode cards (what the controls filter and sort).
CARDS_ID = "episode-cards"
_OUTCOME = {True: "solved", False: "failed"}
_MARK = {True: "\u2713", False: "\u2717"}


@dataclass(frozen=True)
class Report:
    """What :func:`write_report` wrote: the page, and how many runs, evaluations and cards it shows."""

    page: Path
    runs: int
    evaluations: int
    cards: int
    notes: list[str]


@dataclass
class _Run:
    path: Path
    label: str
    config: object
    log: list[dict]
    evaluations: list[Evaluation]
    replay: WorldReplay | None


def run_labels(runs: Sequence[Path]) -> list[str]:
    """Each run's shortest distinct name: its directory's, with as many parents as tell it from
    the others (``run`` and ``round-1/run`` for a run and its DAgger round)."""
    parts = [Path(run).resolve().parts for run in runs]
    for depth in range(1, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-depth:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    raise ReportError(f"the same run is named twice: {[str(run) for run in runs]}")


def write_report(runs: Sequence[str | Path], out: str | Path, *, world: str | Path | None = None,
                 evaluations: Sequence[str] | None = None, episodes: int | None = None) -> Report:
    """Writes the report of ``runs`` to ``out/index.html``. ``world``: where the closed loop ran
    (default: each run's ``eval.world``); ``evaluations``: the closed-loop directories to show
    (default: all); ``episodes``: cards for the first N episodes of each (the tables cover all)."""
    from fnav_train.run.directory import read_run_config

    notes: list[str] = []
    loaded = []
    replays: dict[Path, WorldReplay] = {}
    for path, label in zip(map(Path, runs), run_labels([Path(run) for run in runs])):
        config = read_run_config(path)
        log, skipped = read_log(path / "log.jsonl")
        notes += skipped
        held = read_evaluations(path, evaluations)
        where = world if world is not None else config.eval.world
        if held and where is None:
            raise ReportError(f"{path}: its closed-loop evaluations ran in a world its config does not name "
                              "(eval.world is unset); pass --world DIR")
        replay = replays.setdefault(Path(where), WorldReplay(where)) if held else None
        loaded.append(_Run(path, label, config, log, held, replay))
    names = list(dict.fromkeys(e.name for run in loaded for e in run.evaluations))
    several = len(loaded) > 1
    try:
        page = Page(out, "fnav-train report: " + ", ".join(run.label for run in loaded),
                    " · ".join(str(run.path.resolve()) for run in loaded))
    except OptionError as e:
        raise ReportError(f"--out: {e.detail}") from None
    page.section("Recipe", _side_by_side([(run.label, _recipe(run)) for run in loaded]), anchor="recipe")
    page.section("Curves", _side_by_side([(run.label, _curves(page, run, k)) for k, run in enumerate(loaded)]),
                 anchor="curves")
    tables = "".join(f"<h3>{esc(name)}</h3>" + _side_by_side(
        [(run.label, _table(run, e)) for run in loaded for e in run.evaluations if e.name == name]) for name in names)
    page.section("Closed loop", tables or "<p>No closed-loop evaluation (fnav-train eval RUN --world DIR).</p>",
                 anchor="closed-loop")
    outcomes = _outcomes(loaded)
    cards = []
    for run in loaded:
        for evaluation in run.evaluations:
            for records in evaluation.episodes.values():
                for item in records[:episodes]:
                    cards.append(_card(page, run, evaluation, item, outcomes, len(cards), several))
    agents = list(dict.fromkeys(a for run in loaded for e in run.evaluations for a in e.episodes))
    filters = [("outcome", "outcome", [("solved", "solved"), ("failed", "failed")]),
               ("agent", "agent", [(a, a) for a in agents]),
               ("evaluation", "evaluation", [(n, n) for n in names])]
    if several:
        filters.append(("run", "run", [(run.label, run.label) for run in loaded]))
    page.section("Episodes", controls(CARDS_ID, filters, [
        ("order", "evaluation order"), ("ne", "NE (nearest first)"), ("-ne", "NE (farthest first)"),
        ("steps", "length (shortest first)"), ("-steps", "length (longest first)")])
        + f'<div class="cards" id="{CARDS_ID}">' + "".join(cards) + "</div>", anchor="episodes")
    return Report(page.write(), len(loaded), len(names), len(cards), notes)


def _side_by_side(parts: list[tuple[str, str]]) -> str:
    """The runs' parts in a row, each under its run's name (a lone run's needs none)."""
    named = len(parts) > 1
    return '<div class="side-by-side">' + "".join(f"<div>{f'<h4>{esc(label)}</h4>' if named else ''}{body}</div>"
                                                  for label, body in parts) + "</div>"


def _recipe(run: _Run) -> str:
    from fnav_train.model.config import ObjectiveConfig
    from fnav_train.run.facts import training_history

    config = run.config
    model, data, objectives = config.model, config.data, config.objectives
    if model.kind == "tiny":
        shape = (f"tiny from scratch: {model.tiny.hidden_size} wide, {model.tiny.layers} layers; vision "
                 f"{model.tiny.vision_depth} x {model.tiny.vision_hidden_size}")
    else:
        shape = f"{model.kind} from {model.path}"
    flags = [f.name for f in dataclasses.fields(ObjectiveConfig) if f.type in (bool, "bool")]
    weights = ", ".join(f"{name} {getattr(objectives, f'{name}_weight'):g}" for name in flags
                        if getattr(objectives, name))
    if objectives.policy_class_weights:
        weights += "; policy class weights " + ", ".join(
            f"{name} {w:g}" for name, w in zip(ACTION_NAMES, objectives.policy_class_weights))
    history, history_from = training_history(config)
    logged = run.log[-1]["step"] if run.log else 0
    speeds = [record["samples_per_s"] for record in run.log if "samples_per_s" in record]
    machine = (f"train.device {config.train.device}, precision {config.train.precision}, "
               f"{config.distributed.strategy}")
    if speeds:
        machine += f"; median {statistics.median(speeds):.1f} samples/s"
    mfu = [record["mfu"] for record in run.log if record.get("mfu") is not None]
    if mfu:
        machine += f", median MFU {100 * statistics.median(mfu):.1f}%"
    return facts([
        ("model", f"{shape}; {model.dtype}, spatial {model.spatial_context}, fusion {model.fusion_mode}"),
        ("spatial weights", model.spatial_weights or "none"),
        ("objectives", weights),
        ("data", ", ".join(data.datasets) + f"; targets {data.features}; batch {data.batch_size}"),
        ("history", f"{history} frames ({history_from})"),
        ("steps", f"{logged} logged of {config.schedule.total_steps} ({config.schedule.kind}, warm-up "
                  f"{config.schedule.warmup_steps}); lr {config.optim.lr:g}"),
        ("seeds", f"model {model.init_seed}, data {data.seed}, train {config.train.seed}"),
        ("machine", machine),
    ])


def _curves(page: Page, run: _Run, k: int) -> str:
    if not run.log:
        return "<p>Nothing logged yet.</p>"
    path, source = page.reserve(f"curves-{k}")
    first, last = run.log[0]["step"], run.log[-1]["step"]
    plot_log(run.log, path, f"{run.label}: steps {first}-{last} ({len(run.log)} logged)")
    return f'<img class="curves" src="{esc(source)}" alt="losses, learning rates and closed-loop curve of ' \
           f'{esc(run.label)}">'


def _table(run: _Run, evaluation: Evaluation) -> str:
    header, rows = metrics_table(evaluation.summaries)
    return table(header, rows, data={"run": run.label, "evaluation": evaluation.name},
                 row_data=[{"agent": row[0]} for row in rows], css="metrics")


def _outcomes(runs: list[_Run]) -> dict[tuple[str, object], list[tuple[str, bool]]]:
    """(evaluation, episode id) -> (who, solved) for every run's agents; a reference agent once."""
    outcomes: dict[tuple[str, object], list[tuple[str, bool]]] = {}
    seen = set()
    for run in runs:
        for evaluation in run.evaluations:
            for agent, records in evaluation.episodes.items():
                who = agent if agent in REFERENCE_AGENTS else f"{run.label}: {agent}" if len(runs) > 1 else agent
                for item in records:
                    key = (evaluation.name, item.record["episode_id"])
                    if (key, who) not in seen:
                        seen.add((key, who))
                        outcomes.setdefault(key, []).append((who, item.solved))
    return outcomes


def _card(page: Page, run: _Run, evaluation: Evaluation, item: EpisodeRecord, outcomes, order: int,
          several: bool) -> str:
    record, metrics = item.record, item.record["metrics"]
    episode_id = record["episode_id"]
    stem = f"card-{order:05d}"
    frames = run.replay.frames(item)
    strip = page.strip(frames, record["actions"], f"{stem}-frames")
    map_source = page.image(run.replay.map(item), f"{stem}-map")
    title = " \u00b7 ".join([f"episode {episode_id}", item.agent, evaluation.name] + ([run.label] if several else []))
    solved_by = " ".join(f'<span class="{_OUTCOME[solved]}">{_MARK[solved]} {esc(who)}</span>'
                         for who, solved in outcomes[(evaluation.name, episode_id)])
    figures = facts([("NE", f"{metrics['distance_to_goal']:.2f} m"),
                     ("SR", _OUTCOME[item.solved]), ("SPL", f"{metrics['spl']:.2f}"),
                     ("nDTW", f"{metrics['ndtw']:.2f}"), ("OS", f"{metrics['oracle_success']:.0f}"),
                     ("TL", f"{metrics['path_length']:.2f} m"), ("steps", metrics["steps_taken"])])
    body = (f"<h3>{esc(title)}</h3><div class=\"body\"><img class=\"map\" src=\"{esc(map_source)}\" "
            f"alt=\"top-down map of episode {esc(episode_id)}\"><div>"
            f"<p class=\"instruction\">{esc(record['instruction'])}</p>{figures}"
            f"<p>solved by: {solved_by}</p></div></div>{strip}")
    return card({"outcome": _OUTCOME[item.solved], "agent": item.agent,
                 "evaluation": evaluation.name, "run": run.label, "episode": episode_id,
                 "ne": f"{metrics['distance_to_goal']:.6f}", "steps": metrics["steps_taken"], "order": order}, body)
