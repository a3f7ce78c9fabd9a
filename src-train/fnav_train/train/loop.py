"""The FutureNav training loop on ``torch.distributed`` (no Hugging Face Trainer).

>>> from fnav_train.train.loop import train
>>> from fnav_train.run.loading import load_run_config
>>> train(load_run_config("src-train/configs/smoke-cpu.yaml"), "runs/smoke")     # doctest: +SKIP

One plain process (no ``torchrun`` environment: world size 1) or one process per rank under
``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``; :mod:`fnav_train.train.distributed`).
:func:`train` reads as the recipe of a run, each part from the module that owns it: the run
resolved once (:func:`fnav_train.run.resolved.start_run`: its directory, its tokenizer and every
fact its config decides), which every part below takes, the data stream (:mod:`.data`), the model
(:func:`fnav_train.run.model.build_model`) made ready for the job (:mod:`.parallel`), AdamW and the
schedule (:mod:`.optim`), the checkpointed state (:mod:`.state`), the log (:mod:`.logger`); then
the optimizer steps (:mod:`.step`: ``train.grad_accumulation`` micro-batches of ``data.batch_size``
samples per rank from the elastic, rank-aware sampler; epochs follow one another without a gap),
the closed loop while training (:mod:`.during_training`) and the checkpoints.

Exact resume: a checkpoint holds the model, the optimizer, the schedule, the data position (the
sampler's epoch and the samples consumed) and every rank's RNG states
(:mod:`fnav_train.train.state`); the loop has no other state. So stopping after step N and resuming
gives, step for step, the losses of an uninterrupted run; on another world size the epoch
continues where it stopped (no sample repeated or skipped beyond the sampler's padding). See
``tests/train/test_train_loop.py``.

Stops and failures: SIGTERM or SIGINT stops the run after the step, with a checkpoint (a second
SIGINT at once; ``tests/train/test_signals.py``); a torchrun ``--max-restarts`` restart re-runs
``train`` with the same command, which continues from the newest checkpoint; a collective that
fails because another rank is gone raises ``RankLostError`` naming it (``test_rank_death.py``); a
checkpoint that cannot be written (a full disk) stops the run with a ``CheckpointError`` that says
so, the earlier checkpoints intact (``test_train_disk_full.py``).

The run directory::

    RUN/config.yaml            the resolved config (every field)
    RUN/log.jsonl              one JSON line per logged step (fnav_train.train.logger)
    RUN/tb/                    TensorBoard scalars
    RUN/checkpoints/step-NNNNNNN/, RUN/checkpoints/latest    (fnav_train.run.checkpoints)
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path

from fnav_train.run.checkpoints import CheckpointError, CheckpointManager, step_dir_name
from fnav_train.run.loading import settings_differences
from fnav_train.run.model import autocast, build_model
from fnav_train.run.resolved import ResolvedRun, start_run
from fnav_train.run.schema import RunConfig
from fnav_train.train.data import DataStream
from fnav_train.train.distributed import (
    DistributedContext,
    StopRequest,
    collective_failure,
    init_distributed,
    rank_lost,
    signal_name,
)
from fnav_train.train.during_training import evaluate_during_training
from fnav_train.train.logger import RunLogger
from fnav_train.train.optim import build_optimizer, build_schedule
from fnav_train.train.parallel import parallelize
from fnav_train.train.rng import seed_everything
from fnav_train.train.state import TrainingState
from fnav_train.train.step import optimizer_step

__all__ = ["TrainResult", "train"]


@dataclass
class TrainResult:
    step: int
    stopped_early: bool
    run_dir: Path
    #: The signal the run stopped for (SIGTERM, SIGINT), or None.
    stopped_by: int | None = None


def train(config: RunConfig, run_dir: str | Path, *, resume: bool = False,
          until_step: int | None = None, stop: StopRequest | None = None) -> TrainResult:
    """Trains to ``schedule.total_steps`` (or ``until_step``), writing the run directory.

    ``resume=True`` continues from the newest usable checkpoint in ``run_dir/checkpoints`` (the
    config should be the run's own config.yaml); so does a torchrun restart of the job that
    started the run (:func:`fnav_train.run.directory.start_run_directory`). SIGTERM and SIGINT stop
    it after the step, with a checkpoint (``stop``: a :class:`StopRequest` the caller installed,
    say for a whole DAgger round; else one for the call). A collective that fails because another
    rank is gone raises :class:`fnav_train.train.distributed.RankLostError`. Collective: every
    rank calls it."""
    run_dir = Path(run_dir)
    with contextlib.ExitStack() as stack:
        # Installed first: a signal while the run starts stops it after its first step.
        stop = stop if stop is not None else stack.enter_context(StopRequest())
        context = init_distributed(config)
        stage = "starting the run"
        try:
            run = start_run(config, run_dir, context, resume=resume)
            stream = DataStream(run, context)
            precision = autocast(config, context.device)
            model = build_model(run)
            seed_everything(config.train.seed + context.rank)
            module = parallelize(model, config, context)
            model.train()
            optimizer = build_optimizer(model, config)
            scheduler = build_schedule(optimizer, config)
            state = TrainingState(config, run_dir, context, run.settings, model, optimizer, scheduler, stream)
            if run.resume:
                stage = "loading the newest checkpoint"
                _resume(state, config, run_dir, context, run)

            total_steps = config.schedule.total_steps
            last_step = total_steps if until_step is None else min(total_steps, until_step)
            if state.step >= last_step:
                context.print(f"already at step {state.step} of {total_steps}: nothing to do")
                return TrainResult(state.step, stopped_early=state.step < total_steps, run_dir=run_dir)
            stopped_by = None
            with RunLogger(run_dir, config, context, model, state.step, resumed=run.resume) as logger:
                while state.step < last_step:
                    stage = f"step {state.step + 1}"
                    result = optimizer_step(state, module, config, context, precision)
                    step = state.step
                    closed_loop, evaluation_s = None, 0.0
                    evaluate = config.eval.world is not None and (step % config.eval.every == 0 or step == last_step)
                    if evaluate:
                        stage = f"the closed-loop evaluation after step {step}"
                        started = time.perf_counter()
                        closed_loop = evaluate_during_training(model, run, context, step, precision)
                        evaluation_s = time.perf_counter() - started
                    stage = f"logging step {step}"
                    logger.step_done(result, state,
                                     log=step % config.logging.every == 0 or step == last_step or evaluate,
                                     closed_loop=closed_loop, evaluation_s=evaluation_s)
                    stage = f"the agreement after step {step} whether to stop"
                    stopped_by = stop.agreed(context)
                    if step % config.checkpoint.every == 0 or step == last_step or stopped_by:
                        stage = f"saving checkpoint {step_dir_name(step)}"
                        _save(state, run_dir)
                    if stopped_by:
                        context.print(f"stopped by {signal_name(stopped_by)} after step {step}; continue with: "
                                      f"fnav-train resume {run_dir}")
                        break
            if state.step < total_steps:
                if not stopped_by:
                    context.print(f"stopped at step {state.step} of {total_steps}; continue with: "
                                  f"fnav-train resume {run_dir}")
            else:
                context.print(f"finished: {total_steps} steps; checkpoint "
                              f"{state.manager.directory / step_dir_name(state.step)}")
            return TrainResult(state.step, stopped_early=state.step < total_steps, run_dir=run_dir,
                               stopped_by=stopped_by)
        except BaseException as e:
            # DCP's CheckpointException is a BaseException too; only the program's own exits pass.
            stopping = isinstance(e, KeyboardInterrupt | SystemExit | GeneratorExit)
            failure = collective_failure(e) if context.several_ranks and not stopping else None
            if failure is None:
                raise
            raise rank_lost(context, failure, stage, _newest_checkpoint(config, run_dir), run_dir) from e
        finally:
            context.close()


def _save(state: TrainingState, run_dir: Path) -> None:
    """The step's checkpoint; one that cannot be written (a full disk) stops the run, saying how
    to continue once it can."""
    try:
        state.save()
    except CheckpointError as e:
        raise CheckpointError(f"{e}; then continue with: fnav-train resume {run_dir}") from None


def _newest_checkpoint(config: RunConfig, run_dir: Path) -> str | None:
    """The newest complete checkpoint of the run (read here, no collective), for a message."""
    usable, _ = CheckpointManager(run_dir / "checkpoints", config.checkpoint.keep_last, report=None).candidates()
    return str(usable[0][1]) if usable else None


def _resume(state: TrainingState, config: RunConfig, run_dir: Path, context: DistributedContext,
            run: ResolvedRun) -> None:
    """Loads the newest usable checkpoint into ``state`` (reporting what it skipped), if there is
    one, and says what differs from the run that wrote it: the world size (ranks without RNG
    states of their own get fresh seeds) and the config."""
    loaded = state.manager.load(state.app_state)
    if loaded is None:
        context.print(f"{run_dir}: no checkpoint yet; starting from step 0")
        return
    for note in loaded.skipped:
        context.print(note)
    step, saved_world = state.step, loaded.manifest.get("world_size")
    context.print(f"resuming from {loaded.path} (step {step}, saved by {saved_world} rank(s), "
                  f"now {context.world_size})")
    if state.rng_key not in loaded.keys:
        seed_everything(config.train.seed + context.rank + 1_000_003 * step)
    if isinstance(saved_world, int) and saved_world < context.world_size:
        context.print(f"RNG states: the checkpoint has {saved_world} rank(s)' states; ranks {saved_world} to "
                      f"{context.world_size - 1} start from fresh seeds")
    elif isinstance(saved_world, int) and saved_world > context.world_size:
        context.print(f"RNG states: those of ranks {context.world_size} to {saved_world - 1} are not used")
    saved = loaded.manifest.get("config")
    differences = [] if saved is None else settings_differences(saved, run.settings)
    if differences:
        context.print("the config differs from the one the checkpoint was trained with: " + "; ".join(differences))
