"""What a checkpoint holds of a training run, and where the run stands: the model and optimizer,
the schedule, the progress (steps, samples, the data position) and every rank's RNG states.

:meth:`TrainingState.save` writes it through :class:`fnav_train.run.checkpoints.CheckpointManager`,
which also loads the newest usable one into ``app_state`` when a run resumes
(:func:`fnav_train.train.loop.train`). The loop has no other state, so a resumed run continues step
for step as an uninterrupted one would.
"""

from __future__ import annotations

from pathlib import Path

import torch

from fnav_train.run.checkpoints import WEIGHTS_KEY, CheckpointManager, ModelOptimizerState, ObjectState
from fnav_train.run.schema import RunConfig
from fnav_train.train.distributed import DistributedContext
from fnav_train.train.rng import capture_rng, restore_rng

#: The app-state key of a rank's RNG states (each rank saves its own).
RNG_KEY_PREFIX = "rng_rank"


class TrainingState:
    """The run's checkpointed parts; ``app_state`` is what a checkpoint holds. ``settings``: the
    run's config as plain values; ``stream``: its :class:`fnav_train.train.data.DataStream` (its
    position is part of the progress)."""

    def __init__(self, config: RunConfig, run_dir: Path, context: DistributedContext, settings: dict,
                 model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler, stream):
        self.optimizer, self.scheduler, self.stream = optimizer, scheduler, stream
        self.trainable = [parameter for parameter in model.parameters() if parameter.requires_grad]
        self.progress = {"step": 0, "samples_seen": 0}
        self.rng_key = f"{RNG_KEY_PREFIX}{context.rank:05d}"
        self.app_state = {
            WEIGHTS_KEY: ModelOptimizerState(model, optimizer, include_frozen=config.checkpoint.include_frozen),
            "scheduler": ObjectState(scheduler.state_dict, scheduler.load_state_dict),
            "progress": ObjectState(self._progress_state, self._load_progress),
            self.rng_key: ObjectState(capture_rng, restore_rng),
        }
        # Each checkpoint records the world size and the config (``settings``) it was trained with.
        self.extra = {"world_size": context.world_size, "config": settings}
        self.manager = CheckpointManager(run_dir / "checkpoints", config.checkpoint.keep_last, report=context.print)

    @property
    def step(self) -> int:
        return self.progress["step"]

    def _progress_state(self) -> dict:
        return {**self.progress, "data": self.stream.state()}

    def _load_progress(self, state: dict) -> None:
        self.progress.update(step=int(state["step"]), samples_seen=int(state["samples_seen"]))
        self.stream.load_state(state["data"])

    def save(self) -> Path:
        return self.manager.save(self.step, self.app_state, self.extra)
