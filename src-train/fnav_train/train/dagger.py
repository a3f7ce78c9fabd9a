"""DAgger in the built-in world: the policy drives, the world's exact expert labels every state it
visits, and training continues on the expert data and those states together.

    fnav-train dagger RUN --world WORLD --rounds 2 --steps 600

Round ``r`` (1, 2, ...) starts from the model of the round before (round 1: RUN's newest
checkpoint) and:

1. **rolls out** the policy on the world's ``train`` episodes (the training houses), many side by
   side (:class:`fnav_train.serve.agent.FutureNavAgent`'s batched steps). At each step the expert's
   action from the current pose to the goal (:meth:`fnav_data.world.WorldEnvironment.expert_action`,
   the same rule that drew the expert routes) is the step's label; the action taken is the
   expert's with probability ``beta ** r``, else the policy's. A STOP of the policy away from the
   goal is not taken (the expert's action is), so every rollout ends where the expert says STOP.
   After ``max_steps`` steps the expert drives the rest of the way (still recorded). A rollout the
   expert cannot finish either (stuck against a wall) is left out and counted;
2. **writes** the rollouts in the StreamVLN DAgger layout (``annotations.json`` with each frame's
   label, ``images/<name>/rgb/NNN.png``) that ``fnav-data build-shards --source streamvln:DIR``
   reads, builds their shards (the run's history length) and encodes their feature cache with the
   run's own spatial encoder (``model.spatial_weights``: the encoder the targets come from);
3. **trains** a run of ``steps`` optimizer steps on the run's datasets plus every round's DAgger
   shards so far, starting from the previous model's weights (``model.init_checkpoint``), with the
   run's recipe otherwise (a fresh optimizer and schedule).

Every stage is kept under ``RUN/dagger/round-R/`` (``rollouts/``, ``shards/``, ``run/``, and
``round.json`` once the round is complete), so a rerun continues where it stopped, and the same
options give the same files (the mixing is seeded by ``seed``, the round and the episode). Each
rollout is kept as it ends (``rollouts/ended/``), so a round stopped while rolling out loses only
the rollouts still running. SIGTERM and SIGINT stop a round at a safe point (after the batched step
of the rollouts, between stages, or after a training step with a checkpoint) and say where a rerun
continues (``tests/train/test_signals.py``).

What the labels mean for the other objectives: the policy learns the expert's label at every
visited state; the inverse-dynamics label of a sample is the action the agent took before it (the
annotations' ``taken_actions``), and where the action taken was not the label, the next frame is
no outcome of the labelled action, so that sample has no forward/generation target.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fnav_train.actions import ACTION_NAMES, STOP
from fnav_train.errors import FnavTrainError

if TYPE_CHECKING:
    from fnav_train.train.distributed import StopRequest

ROUNDS_DIR = "dagger"
ROUND_FILE = "round.json"
STREAMVLN_NAME = "FnavDagger"
#: ``ROUND/rollouts/ended/``: each rollout's record as it ends (a stopped round keeps them).
ENDED_DIR = "ended"
#: Where a DAgger round's signal stops it (the line printed when the signal comes).
SAFE_POINT = ("the next safe point of the DAgger round (the rollouts that ended are kept; training stops at the "
              "end of its step, with a checkpoint)")
#: At most this many expert steps finish a rollout after the policy's ``max_steps``.
EXPERT_TAIL_STEPS = 400


class DaggerError(FnavTrainError, RuntimeError):
    """A DAgger round that cannot run (the run, the world or an earlier round's files); the
    message names the path."""


@dataclass(frozen=True)
class DaggerOptions:
    rounds: int = 1
    steps: int = 600
    beta: float = 0.5
    episodes: int | None = None
    max_steps: int = 120
    parallel: int = 16
    seed: int = 0


@dataclass
class Rollout:
    """One rollout: its frames (PNG bytes), each frame's expert label, and the actions taken."""

    episode_id: object
    instruction: str
    frames: list[bytes]
    labels: list[int]
    taken: list[int]

    @property
    def disagreements(self) -> int:
        """Steps where the policy's own action was taken and it was not the label."""
        return sum(label != taken for label, taken in zip(self.labels, self.taken))


def _png(rgb: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, "PNG")
    return buffer.getvalue()


class _Slot:
    def __init__(self, episode, env, state, rgb, rng):
        self.episode, self.env, self.state, self.rgb, self.rng = episode, env, state, rgb, rng
        self.rollout = Rollout(episode.episode_id, episode.instruction, [], [], [])
        self.previous: int | None = None

    def record(self, label: int, taken: int) -> None:
        self.rollout.frames.append(_png(self.rgb))
        self.rollout.labels.append(label)
        self.rollout.taken.append(taken)


def roll_out(agent, envs: Sequence, episodes: Sequence, *, beta: float, seed: int, round_index: int,
             max_steps: int, done: Callable[[int, Rollout | None], None] | None = None,
             stop: Callable[[], bool] | None = None) -> list[Rollout | None] | None:
    """The rollouts of ``episodes`` (world episodes) on ``envs`` (:class:`WorldEnvironment`s) side
    by side, one batched policy step for all of them; None for a rollout the expert could not
    finish. ``done(index, rollout)`` is called as each ends (``index`` into ``episodes``). When
    ``stop()`` turns true (checked after each batched step) the rollouts still running are dropped
    and None is returned: each one's own seed makes it the same when it is run again."""
    waiting = list(enumerate(episodes))
    results: dict[int, Rollout | None] = {}
    slots: list[tuple[int, _Slot] | None] = [None] * len(envs)

    def finish(k: int, rollout: Rollout | None) -> None:
        index, _ = slots[k]  # type: ignore[misc]
        results[index] = rollout
        if done is not None:
            done(index, rollout)
        slots[k] = None

    while waiting or any(slot is not None for slot in slots):
        for k, env in enumerate(envs):
            if slots[k] is None and waiting:
                index, episode = waiting.pop(0)
                key = zlib.crc32(str(episode.episode_id).encode("utf-8"))
                rng = np.random.default_rng([seed, round_index, key])
                slots[k] = (index, _Slot(episode, env, agent.start(episode.instruction, episode.episode_id),
                                         env.reset(episode), rng))
        active = [(k, entry[1]) for k, entry in enumerate(slots) if entry is not None]
        policy = agent.act_batch([slot.state for _, slot in active], [slot.rgb for _, slot in active])
        for (k, slot), action in zip(active, policy):
            label = slot.env.expert_action(previous=slot.previous)
            taken = label if (label == STOP or action == STOP or slot.rng.random() < beta) else int(action)
            slot.record(label, taken)
            if label == STOP:
                finish(k, slot.rollout)
                continue
            slot.rgb, _ = slot.env.step(taken)
            slot.previous = taken
            if len(slot.rollout.labels) >= max_steps:
                finish(k, _expert_tail(slot))
        if stop is not None and stop() and len(results) < len(episodes):
            return None
    return [results[index] for index in range(len(episodes))]


def _expert_tail(slot: _Slot) -> Rollout | None:
    """The expert drives the rest of the way, recorded; None if it does not reach the goal."""
    for _ in range(EXPERT_TAIL_STEPS):
        label = slot.env.expert_action(previous=slot.previous)
        slot.record(label, label)
        if label == STOP:
            return slot.rollout
        slot.rgb, _ = slot.env.step(label)
        slot.previous = label
    return None


def write_rollout(rollout: Rollout, root: Path, round_index: int) -> dict:
    """One rollout's frames in the StreamVLN layout under ``root`` (``images/<name>/rgb/NNN.png``);
    its ``annotations.json`` entry: ``actions[k]`` the label of frame ``k - 1`` (a dummy -1 first;
    the STOP after the last frame implied) and ``taken_actions[k]`` what the agent did after it,
    in the same convention (the readers' DAgger field: previous-action labels and next-frame links
    follow it)."""
    name = f"round{round_index}_{rollout.episode_id}"
    rgb_dir = root / "images" / name / "rgb"
    shutil.rmtree(rgb_dir, ignore_errors=True)  # frames of a run stopped while writing them
    rgb_dir.mkdir(parents=True)
    for t, data in enumerate(rollout.frames):
        (rgb_dir / f"{t:03d}.png").write_bytes(data)
    if rollout.labels[-1] != STOP:
        raise AssertionError(f"rollout of episode {rollout.episode_id} does not end with the expert's STOP")
    return {"id": name, "video": f"images/{name}", "instructions": [rollout.instruction],
            "actions": [-1] + rollout.labels[:-1], "taken_actions": [-1] + rollout.taken[:-1]}


def write_annotations(entries: Sequence[dict], root: Path) -> Path:
    """``root/annotations.json`` (the StreamVLN folder ``fnav-data build-shards`` reads), written
    once every rollout's frames are (:func:`write_rollout`)."""
    from fnav_train.atomic import write_text

    return write_text(root / "annotations.json", json.dumps(list(entries), indent=1) + "\n")


class _EndedRollouts:
    """``ROUND/rollouts/ended/NNNNN.json``: each rollout of a round as it ends (its frames written
    first, the record last), so a round stopped while rolling out keeps them and a rerun runs
    only the others. A record names the options it was made with; a rerun with others is refused."""

    def __init__(self, rollouts_dir: Path, made_with: dict):
        self.directory = rollouts_dir / ENDED_DIR
        self.made_with = made_with

    def read(self, episodes: Sequence) -> dict[int, dict]:
        """Index into ``episodes`` -> the record of its rollout, for those that ended."""
        records = {}
        for path in sorted(self.directory.glob("*.json")) if self.directory.is_dir() else []:
            record = json.loads(path.read_text(encoding="utf-8"))
            index = record["index"]
            episode_id = episodes[index].episode_id if index < len(episodes) else None
            if record["made_with"] != self.made_with or record["episode_id"] != str(episode_id):
                raise DaggerError(f"{path}: this rollout was made for episode {record['episode_id']} with "
                                  f"{record['made_with']}, this run asks for episode {episode_id} with "
                                  f"{self.made_with}; rerun with the options it was made with, or remove "
                                  f"{self.directory.parent.parent} to make the round anew")
            records[index] = record
        return records

    def write(self, index: int, episode, rollout: Rollout | None, root: Path, round_index: int) -> None:
        from fnav_train.atomic import write_text

        annotation = None if rollout is None else write_rollout(rollout, root, round_index)
        record = {"index": index, "episode_id": str(episode.episode_id), "made_with": self.made_with,
                  "annotation": annotation, "steps": 0 if rollout is None else len(rollout.labels),
                  "disagreements": 0 if rollout is None else rollout.disagreements}
        write_text(self.directory / f"{index:05d}.json", json.dumps(record) + "\n")


@dataclass
class RoundSummary:
    round: int
    beta: float
    rollouts: int
    left_out: int
    steps: int
    disagreements: int
    shards: str
    run: str
    checkpoint: str

    def line(self) -> str:
        share = self.disagreements / max(self.steps, 1)
        return (f"round {self.round} (beta {self.beta:g}): {self.rollouts} rollouts, {self.steps} labelled steps "
                f"({100 * share:.1f}% taken by the policy against its label), {self.left_out} left out (the expert "
                f"could not finish them); shards {self.shards}; trained {self.run}")


@dataclass
class DaggerOutcome:
    """What :func:`run_dagger` did: every round done (``rounds``), and the signal that stopped it
    before the last was (``stopped_by``: SIGTERM, SIGINT), or None."""

    rounds: list[RoundSummary]
    stopped_by: int | None = None


def run_dagger(run_dir: str | Path, world_dir: str | Path, options: DaggerOptions, *,
               report: Callable[[str], None] = print, progress: bool = True,
               stop: StopRequest | None = None) -> DaggerOutcome:
    """Runs (or continues) ``options.rounds`` DAgger rounds for the run in ``run_dir`` in the
    world ``world_dir``. SIGTERM and SIGINT stop it at a safe point (``stop``, else one installed
    for the call): the rollouts that ended are kept, training stops after its step with a
    checkpoint, and the report says where a rerun continues. See the module doc."""
    from fnav_data.world import WorldEnvironment, WorldError

    from fnav_train.run.facts import training_history
    from fnav_train.run.directory import read_run_config
    from fnav_train.train.distributed import StopRequest

    run = Path(run_dir)
    base = read_run_config(run)
    if base.model.spatial_weights is None and base.data.features is not None:
        raise DaggerError(f"{run}: the run's feature targets need the spatial encoder's weights "
                          "(model.spatial_weights) to encode the DAgger frames")
    try:
        env = WorldEnvironment(world_dir, "train", max_episodes=options.episodes,
                               max_steps=options.max_steps + EXPERT_TAIL_STEPS + 1)
    except WorldError as e:
        raise DaggerError(f"--world: {e}") from None
    history, _ = training_history(base)
    summaries: list[RoundSummary] = []
    previous_run = run
    datasets = list(base.data.datasets)
    with contextlib.ExitStack() as stack:
        stop = stop if stop is not None else stack.enter_context(StopRequest(SAFE_POINT))
        for round_index in range(1, options.rounds + 1):
            directory = run / ROUNDS_DIR / f"round-{round_index}"
            marker = directory / ROUND_FILE
            if marker.exists():
                summary = RoundSummary(**json.loads(marker.read_text(encoding="utf-8")))
                _check_round_steps(directory, read_run_config(Path(summary.run)).schedule.total_steps, options)
                report(f"{summary.line()} (done before)")
            else:
                summary = _round(base, history, env, world_dir, options, round_index, directory, previous_run,
                                 datasets, stop, report, progress)
                if summary is None:
                    return DaggerOutcome(summaries, stopped_by=stop.signal)
                marker.write_text(json.dumps(asdict(summary), indent=1) + "\n", encoding="utf-8")
                report(summary.line())
            datasets = list(read_run_config(Path(summary.run)).data.datasets)
            previous_run = Path(summary.run)
            summaries.append(summary)
    return DaggerOutcome(summaries)


def _round(base, history: int | None, env, world_dir, options: DaggerOptions, round_index: int, directory: Path,
           previous_run: Path, datasets: list[str], stop: StopRequest, report: Callable[[str], None],
           progress: bool) -> RoundSummary | None:
    """Round ``round_index``'s stages (in ``directory``) that are not done yet: rollouts, shards,
    feature targets, training; its summary, or None when a signal stopped it (reported, with where
    a rerun goes on)."""
    import fnav_data
    from fnav_data.conventions import source_spec
    from tqdm import tqdm

    from fnav_train.run.checkpoints import step_dir_name
    from fnav_train.run.directory import read_run_config
    from fnav_train.run.model import load_run_model
    from fnav_train.serve.agent import run_agent
    from fnav_train.train.distributed import signal_name
    from fnav_train.train.loop import train

    beta = options.beta ** round_index
    rollouts_dir, shards, round_run = directory / "rollouts", directory / "shards", directory / "run"
    root = rollouts_dir / STREAMVLN_NAME
    annotations = root / "annotations.json"

    def stopped(doing: str, then: str) -> None:
        report(f"round {round_index} stopped by {signal_name(stop.signal)} {doing}; rerun the same command to "
               f"continue: {then}")

    if not annotations.exists():
        episodes = env.episodes()
        ended = _EndedRollouts(rollouts_dir, {"beta": beta, "seed": options.seed, "max_steps": options.max_steps})
        records = ended.read(episodes)
        pending = [index for index in range(len(episodes)) if index not in records]
        if pending:
            model, resolved, step = load_run_model(previous_run, report=None)
            agent = run_agent(model, resolved, max_steps=options.max_steps + EXPERT_TAIL_STEPS + 1)
            before = f" ({len(records)} ended before)" if records else ""
            report(f"round {round_index}: rolling out {previous_run} (step {step}) on {len(pending)} of "
                   f"{len(episodes)} train episodes of {world_dir}{before}, beta {beta:g}")

            def done(position: int, rollout: Rollout | None) -> None:
                index = pending[position]
                ended.write(index, episodes[index], rollout, root, round_index)
                bar.update(1)

            with tqdm(total=len(episodes), initial=len(records), desc=f"dagger round {round_index}",
                      unit="rollout", disable=None if progress else True, dynamic_ncols=True) as bar:
                results = roll_out(agent, env.parallel(options.parallel), [episodes[i] for i in pending], beta=beta,
                                   seed=options.seed, round_index=round_index, max_steps=options.max_steps,
                                   done=done, stop=lambda: stop.requested)
            if results is None:
                now = ended.read(episodes)
                stopped("while rolling out", f"{len(now)} of {len(episodes)} rollouts ended and are kept in "
                        f"{ended.directory}; the other {len(episodes) - len(now)} run again")
                return None
            records = ended.read(episodes)
        kept = [records[index] for index in range(len(episodes)) if records[index]["annotation"] is not None]
        if not kept:
            raise DaggerError(f"round {round_index}: the expert finished none of the {len(records)} rollouts")
        write_annotations([record["annotation"] for record in kept], root)
        (directory / "rollouts.json").write_text(json.dumps(
            {"left_out": len(records) - len(kept), "steps": sum(record["steps"] for record in kept),
             "disagreements": sum(record["disagreements"] for record in kept), "rollouts": len(kept)}) + "\n",
            encoding="utf-8")
    counts = json.loads((directory / "rollouts.json").read_text(encoding="utf-8"))
    if stop.requested:
        stopped("after its rollouts", f"they are kept ({annotations}); their shards are built next")
        return None
    if not (shards / "manifest.json").exists():
        spec = source_spec("streamvln", str(root), name=f"dagger-round-{round_index}")
        options_ = {} if history is None else {"max_history": history}
        fnav_data.build_shards([spec], shards, overwrite=True, **options_)
    if base.data.features is not None:
        _encode_targets(base, shards)
    if stop.requested:
        stopped("after building its shards", f"they are kept ({shards}); its training starts next")
        return None
    datasets = datasets + [str(shards)]
    checkpoint = round_run / "checkpoints" / step_dir_name(options.steps)
    if not checkpoint.exists():
        if (round_run / "config.yaml").exists():
            resumed = read_run_config(round_run)
            _check_round_steps(directory, resumed.schedule.total_steps, options)
            result = train(resumed, round_run, resume=True, stop=stop)
        else:
            result = train(_round_config(base, datasets, previous_run, options.steps), round_run, stop=stop)
        if result.stopped_by:
            stopped(f"while training {round_run}", f"its training resumes from step {result.step} of "
                    f"{options.steps} (the checkpoint it saved)")
            return None
    return RoundSummary(round=round_index, beta=beta, rollouts=counts["rollouts"], left_out=counts["left_out"],
                        steps=counts["steps"], disagreements=counts["disagreements"], shards=str(shards),
                        run=str(round_run), checkpoint=str(checkpoint))


def _check_round_steps(directory: Path, steps: int, options: DaggerOptions) -> None:
    """A round kept from an earlier run (done, or stopped while training) is reused only under the
    --steps its training was made for: its checkpoint and the next round's weights depend on them."""
    if steps != options.steps:
        raise DaggerError(f"{directory}: this round's training is {steps} steps long, this run asks for --steps "
                          f"{options.steps}; rerun with --steps {steps}, or remove {directory} (and the rounds after "
                          "it) to make the round anew")


def _round_config(base, datasets: list[str], previous_run: Path, steps: int):
    """The base run's recipe on ``datasets``, ``steps`` steps, from the newest checkpoint of
    ``previous_run``."""
    import dataclasses

    from fnav_train.run.checkpoints import CheckpointManager
    from fnav_train.run.tokenizer import tokenizer_path
    from fnav_train.run.directory import read_run_config

    candidates, _ = CheckpointManager(previous_run / "checkpoints", keep_last=1, report=None).candidates()
    if not candidates:
        raise DaggerError(f"{previous_run}: no complete checkpoint to start the round from")
    _, newest = candidates[0]
    warmup = min(base.schedule.warmup_steps, max(0, steps - 1))
    # The weights come with their vocabulary: the previous model's tokenizer, not one made anew.
    tokenizer = tokenizer_path(read_run_config(previous_run), previous_run)
    return dataclasses.replace(
        base,
        model=dataclasses.replace(base.model, init_checkpoint=str(newest)),
        data=dataclasses.replace(base.data, datasets=list(datasets), tokenizer=tokenizer),
        schedule=dataclasses.replace(base.schedule, total_steps=steps, warmup_steps=warmup),
        checkpoint=dataclasses.replace(base.checkpoint, every=min(base.checkpoint.every, steps)),
    )


def _encode_targets(config, shards: Path) -> None:
    """The DAgger shards' feature cache: the run's spatial encoder, as its targets were made."""
    from fnav_data.features import encode_features, open_features

    name = config.data.features
    meta = shards / "features" / name / "meta.json"
    if meta.exists() and json.loads(meta.read_text(encoding="utf-8")).get("complete"):
        return
    from fnav_train.model.spatial.registry import build_vggt_feature_encoder

    size = "tiny" if config.model.kind == "tiny" else "1b"
    encoder = build_vggt_feature_encoder(config.model.spatial_weights, size=size)
    encode_features(shards, encoder, name=name)
    reference = open_features(config.data.datasets[0], name)
    made = open_features(shards, name)
    if reference.dim != made.dim:
        raise DaggerError(f"{shards}: the DAgger feature cache {name!r} is {made.dim}-d, "
                          f"the run's is {reference.dim}-d")


__all__ = ["ACTION_NAMES", "DaggerError", "DaggerOptions", "DaggerOutcome", "Rollout", "RoundSummary", "roll_out",
           "run_dagger", "write_annotations", "write_rollout"]
