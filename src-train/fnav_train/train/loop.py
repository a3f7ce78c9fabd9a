"""The FutureNav training loop on ``torch.distributed`` (no Hugging Face Trainer).

>>> from fnav_train.train.loop import train
>>> from fnav_train.run.config import load_run_config
>>> train(load_run_config("src-train/configs/smoke-cpu.yaml"), "runs/smoke")     # doctest: +SKIP

One plain process (no ``torchrun`` environment: world size 1) or one process per rank under
``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``; :mod:`fnav_train.train.distributed`). Each
optimizer step takes ``train.grad_accumulation`` micro-batches of ``data.batch_size`` samples per
rank from the elastic, rank-aware sampler (:mod:`fnav_train.train.data`; epochs follow one another
without a gap; gradients are synchronised on the last micro-batch only), clips the global gradient
norm and steps AdamW and the warmup + cosine schedule (:mod:`fnav_train.train.optim`).

Exact resume: a checkpoint holds the model, the optimizer, the schedule, the data position (the
sampler's epoch and the samples consumed) and every rank's RNG states
(:mod:`fnav_train.train.rng`); the loop has no other state. So stopping after step N and resuming
gives, step for step, the losses of an uninterrupted run; on another world size the epoch
continues where it stopped (no sample repeated or skipped beyond the sampler's padding). See
``tests/train/test_train_loop.py``.

The run directory::

    RUN/config.yaml            the resolved config (every field)
    RUN/log.jsonl              one JSON line per logged step (fnav_train.train.logger)
    RUN/tb/                    TensorBoard scalars
    RUN/checkpoints/step-NNNNNNN/, RUN/checkpoints/latest    (fnav_train.run.checkpoints)
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from fnav_data.model_inputs import to_model_inputs
from fnav_train.train.mfu import language_model_parameters, model_flops_utilisation, peak_tflops
from fnav_train.run.checkpoints import CheckpointManager, ModelOptimizerState, ObjectState, step_dir_name
from fnav_train.run.config import ConfigError, RunConfig, run_config_to_dict, save_run_config
from fnav_train.train.data import DataStream
from fnav_train.train.distributed import (
    DistributedContext,
    all_reduce_mean,
    gather_indices,
    gradient_sync,
    init_distributed,
    parallelize,
)
from fnav_train.train.logger import RunLogger
from fnav_train.run.model import (
    autocast,
    build_model,
    build_tokenizer,
    check_instructions_readable,
    write_run_tokenizer,
)
from fnav_train.train.optim import build_optimizer, group_lrs, lr_factor
from fnav_train.train.rng import capture_rng, restore_rng, rng_key, saved_rng_keys, seed_everything


__all__ = ["TrainResult", "train"]


@dataclass
class TrainResult:
    step: int
    stopped_early: bool
    run_dir: Path


class _StopRequest:
    """SIGTERM (a scheduler's preemption notice): finish the step, checkpoint, exit."""

    def __init__(self):
        self.requested = False
        self.previous = None
        if hasattr(signal, "SIGTERM"):
            try:
                self.previous = signal.signal(signal.SIGTERM, self._handle)
            except ValueError:  # not the main thread
                self.previous = None

    def _handle(self, signum, frame) -> None:
        self.requested = True

    def agreed(self, context: DistributedContext) -> bool:
        if not (context.group and context.world_size > 1):
            return self.requested
        flag = torch.tensor([1.0 if self.requested else 0.0], device=context.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)


def train(config: RunConfig, run_dir: str | Path, *, resume: bool = False,
          until_step: int | None = None) -> TrainResult:
    """Trains to ``schedule.total_steps`` (or ``until_step``), writing the run directory.

    ``resume=True`` continues from the newest usable checkpoint in ``run_dir/checkpoints`` (the
    config should be the run's own config.yaml). Collective: every rank calls it."""
    run_dir = Path(run_dir)
    context = init_distributed(config)
    try:
        return _train(config, run_dir, context, resume=resume, until_step=until_step)
    finally:
        context.close()


def _train(config: RunConfig, run_dir: Path, context: DistributedContext, *, resume: bool,
           until_step: int | None) -> TrainResult:
    if not resume and (run_dir / "config.yaml").exists():  # every rank checks before anyone writes
        raise ConfigError(f"{run_dir}: already holds a run (config.yaml); continue it with "
                          f"`fnav-train resume {run_dir}`, or choose a new --out")
    context.barrier()
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_run_config(config, run_dir / "config.yaml")
        write_run_tokenizer(config, run_dir)
    context.barrier()

    trainer = _Trainer(config, run_dir, context)
    if resume:
        trainer.restore()
    total_steps = config.schedule.total_steps
    last_step = total_steps if until_step is None else min(total_steps, until_step)
    step = trainer.progress["step"]
    if step >= last_step:
        context.print(f"already at step {step} of {total_steps}: nothing to do")
        return TrainResult(step, stopped_early=step < total_steps, run_dir=run_dir)

    logger = RunLogger(run_dir, config, context, step, resumed=resume)
    stop = _StopRequest()
    throughput = _Throughput()
    try:
        while step < last_step:
            result = trainer.optimizer_step()
            step = trainer.progress["step"]
            throughput.add(result.global_samples, result.global_tokens)
            logger.step_done()
            evaluate = config.eval.world is not None and (step % config.eval.every == 0 or step == last_step)
            if step % config.logging.every == 0 or step == last_step or evaluate:
                record = trainer.log_record(result, throughput.rates())
                if evaluate:
                    record["closed_loop"] = trainer.closed_loop(step)
                    throughput.rates()  # the evaluation's time is not training time
                logger.log(record)
            stopping = stop.agreed(context)
            if step % config.checkpoint.every == 0 or step == last_step or stopping:
                trainer.save()
            if stopping:
                context.print(f"stopped by SIGTERM after step {step}; continue with: fnav-train resume {run_dir}")
                break
    finally:
        stop.restore()
        logger.close()
    if step < total_steps:
        context.print(f"stopped at step {step} of {total_steps}; continue with: fnav-train resume {run_dir}")
    else:
        context.print(f"finished: {total_steps} steps; checkpoint {trainer.manager.directory / step_dir_name(step)}")
    return TrainResult(step, stopped_early=step < total_steps, run_dir=run_dir)


@dataclass
class _StepResult:
    """One optimizer step: the loss sums over its micro-batches (this rank), what it read."""

    loss_sums: dict[str, torch.Tensor]
    indices: list[int]
    global_samples: int
    global_tokens: int
    grad_norm: torch.Tensor
    lrs: dict[str, float]


class _Throughput:
    """Samples and tokens per second since the last logged step."""

    def __init__(self):
        self.start, self.samples, self.tokens = time.perf_counter(), 0, 0

    def add(self, samples: int, tokens: int) -> None:
        self.samples += samples
        self.tokens += tokens

    def rates(self) -> tuple[float, float]:
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        rates = (self.samples / elapsed, self.tokens / elapsed)
        self.start, self.samples, self.tokens = time.perf_counter(), 0, 0
        return rates


class _Trainer:
    """The run's parts (data, model, optimizer, schedule, checkpoints) and one optimizer step.

    Everything a step depends on is in ``app_state``, which is what a checkpoint holds."""

    def __init__(self, config: RunConfig, run_dir: Path, context: DistributedContext):
        self.config, self.run_dir, self.context = config, run_dir, context
        chat = build_tokenizer(config, run_dir)
        check_instructions_readable(config, chat, context.print)
        self.stream = DataStream(config, chat, context)
        self.model = build_model(config, chat)
        seed_everything(config.train.seed + context.rank)
        self.module = parallelize(self.model, config, context)
        self.model.train()
        self.optimizer = build_optimizer(self.model, config)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: lr_factor(step, config))
        self.trainable = [parameter for parameter in self.model.parameters() if parameter.requires_grad]
        self.progress = {"step": 0, "samples_seen": 0}
        self.app_state = {
            "weights": ModelOptimizerState(self.model, self.optimizer, include_frozen=config.checkpoint.include_frozen),
            "scheduler": ObjectState(self.scheduler.state_dict, self.scheduler.load_state_dict),
            "progress": ObjectState(self._progress_state, self._load_progress),
            rng_key(context.rank): ObjectState(capture_rng, restore_rng),
        }
        self.manager = CheckpointManager(run_dir / "checkpoints", config.checkpoint.keep_last, report=context.print)
        self.peak_tflops = config.logging.peak_tflops
        if self.peak_tflops is None and context.device.type == "cuda":
            self.peak_tflops = peak_tflops(torch.cuda.get_device_name(context.device))
        self.lm_parameters = language_model_parameters(self.model)

    # -- state ----------------------------------------------------------------------------
    def _progress_state(self) -> dict:
        return {**self.progress, "data": self.stream.state()}

    def _load_progress(self, state: dict) -> None:
        self.progress.update(step=int(state["step"]), samples_seen=int(state["samples_seen"]))
        self.stream.load_state(state["data"])

    def save(self) -> None:
        extra = {"world_size": self.context.world_size, "config": run_config_to_dict(self.config)}
        self.manager.save(self.progress["step"], self.app_state, extra)

    def restore(self) -> None:
        """Loads the newest usable checkpoint (reporting what it skipped), if there is one."""
        context = self.context
        loaded = self.manager.load(self.app_state)
        if loaded is None:
            context.print(f"{self.run_dir}: no checkpoint yet; starting from step 0")
            return
        for note in loaded.skipped:
            context.print(note)
        step, saved_world = self.progress["step"], loaded.manifest.get("world_size")
        context.print(f"resuming from {loaded.path} (step {step}, saved by {saved_world} rank(s), "
                      f"now {context.world_size})")
        if rng_key(context.rank) not in saved_rng_keys(loaded.path):
            seed_everything(self.config.train.seed + context.rank + 1_000_003 * step)
        if isinstance(saved_world, int) and saved_world < context.world_size:
            context.print(f"RNG states: the checkpoint has {saved_world} rank(s)' states; ranks {saved_world} to "
                          f"{context.world_size - 1} start from fresh seeds")
        elif isinstance(saved_world, int) and saved_world > context.world_size:
            context.print(f"RNG states: those of ranks {context.world_size} to {saved_world - 1} are not used")
        _check_same_config(loaded.manifest.get("config"), self.config, context)

    # -- one step -------------------------------------------------------------------------
    def optimizer_step(self) -> _StepResult:
        config, context = self.config, self.context
        accumulation = config.train.grad_accumulation
        sums: dict[str, torch.Tensor] = {}
        indices: list[int] = []
        tokens = 0
        for micro in range(accumulation):
            batch, batch_indices = self.stream.next_batch()
            indices.extend(batch_indices)
            tokens += int(batch["attention_mask"].sum())
            # Float batches are moved; 8-bit ones (data.pixel_dtype uint8) become the float inputs there.
            batch = to_model_inputs(batch, context.device, qwen_source=config.data.qwen_source)
            with gradient_sync(self.module, micro == accumulation - 1):
                with autocast(config, context.device):
                    output = self.module(**batch)
                (output.loss / accumulation).backward()
            for name, value in (("total", output.loss), *output.losses.items()):
                sums[name] = sums.get(name, 0.0) + value.detach().float()
        clip = config.optim.grad_clip if config.optim.grad_clip is not None else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.trainable, clip)
        lrs = group_lrs(self.optimizer)  # the ones this step uses
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        counts = torch.tensor([len(indices), tokens], dtype=torch.float64, device=context.device)
        if context.group and context.world_size > 1:
            dist.all_reduce(counts)
        self.progress["step"] += 1
        self.progress["samples_seen"] += int(counts[0])
        return _StepResult(sums, indices, int(counts[0]), int(counts[1]), grad_norm, lrs)

    def closed_loop(self, step: int) -> dict | None:
        """``eval``'s closed-loop figures of the model as it is at ``step`` (rank 0 evaluates, the
        other ranks wait; None there). Uses no random state, so a resumed run is unchanged."""
        from fnav_train.serve.agent import run_agent
        from fnav_train.evaluate.world import evaluate_in_world

        settings, figures = self.config.eval, None
        if self.context.is_main:
            agent, _ = run_agent(self.model, self.config, self.run_dir, device=self.context.device,
                                 max_steps=settings.max_steps)
            out = self.run_dir / "eval" / DURING_TRAINING_DIR / step_dir_name(step)
            with autocast(self.config, self.context.device):
                result = evaluate_in_world({"model": agent}, settings.world, settings.split, out,
                                           episodes=settings.episodes, max_steps=settings.max_steps, maps=0,
                                           progress=False, parallel=settings.parallel, report=self.context.print)
            self.model.train()
            summary = result["summaries"]["model"]
            figures = {"split": settings.split, "episodes": summary["episodes"],
                       **{key: summary[key] for key in ("success", "spl", "oracle_success", "distance_to_goal")}}
            self.context.print(f"step {step}: closed loop on {summary['episodes']} {settings.split} episodes: "
                               f"SR {summary['success']:.3f}, SPL {summary['spl']:.3f}, "
                               f"NE {summary['distance_to_goal']:.2f} m")
        self.context.barrier()
        return figures

    def log_record(self, result: _StepResult, rates: tuple[float, float]) -> dict:
        """The log line of a step: losses averaged over micro-batches and ranks. Collective."""
        names = list(result.loss_sums)
        stacked = torch.stack([result.loss_sums[name] for name in names]) / self.config.train.grad_accumulation
        losses = dict(zip(names, all_reduce_mean(stacked, self.context).tolist()))
        objectives = self.config.objectives
        record = {
            "step": self.progress["step"],
            "epoch": self.stream.epoch,
            "samples_seen": self.progress["samples_seen"],
            "loss": losses.pop("total"),
            "losses": losses,
            "weighted_losses": {name: objectives.weight(name) * value for name, value in losses.items()},
            "lr": result.lrs,
            "grad_norm": _as_float(result.grad_norm),
            "samples_per_s": rates[0],
            "tokens_per_s": rates[1],
        }
        if self.peak_tflops is not None:
            record["mfu"] = model_flops_utilisation(rates[1], self.lm_parameters, self.context.world_size,
                                                    self.peak_tflops)
        if self.config.logging.sample_indices:
            record["sample_indices"] = gather_indices(result.indices, self.context)
        return record


#: Where a run's closed-loop evaluations while training go (``eval.world``).
DURING_TRAINING_DIR = "during_training"


def _as_float(value: torch.Tensor) -> float:
    if hasattr(value, "full_tensor"):  # a DTensor (FSDP)
        value = value.full_tensor()
    return float(value)


def _check_same_config(saved: dict | None, config: RunConfig, context: DistributedContext) -> None:
    """Names the settings that differ from the ones the checkpoint was trained with."""
    if saved is None:
        return
    current = run_config_to_dict(config)
    differences = []

    def walk(a: Any, b: Any, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                walk(a.get(name), b.get(name), f"{key}.{name}" if key else name)
        elif a != b:
            differences.append(f"{key}: {a!r} -> {b!r}")

    walk(saved, current, "")
    if differences:
        context.print("the config differs from the one the checkpoint was trained with: " + "; ".join(differences))
