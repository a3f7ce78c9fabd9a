"""A run's log: ``RUN/log.jsonl`` (one JSON line per logged step: the losses averaged over
micro-batches and ranks, learning rates, gradient norm, throughput, MFU, the closed loop's
figures), TensorBoard scalars under ``RUN/tb/`` and the progress bar; rank 0 writes them.

Model FLOPs utilisation (``mfu``, on a GPU): how much of the accelerators' dense bf16 peak the
training step uses. The estimate counts ``6 · N`` FLOPs per text token (forward 2N, backward 4N) for the language
model's ``N`` parameters (embeddings and LM head included), the standard dense-transformer
approximation. It leaves out attention's sequence-length term, the frozen vision tower's and
spatial encoder's forward passes and the heads, so it is a lower bound on the work done; the
same estimate across runs compares them.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from fnav_train.atomic import append_text, write_text
from fnav_train.run.schema import RunConfig
from fnav_train.train.distributed import DistributedContext


#: Dense (no sparsity) bf16 tensor-core peaks, TFLOP/s per device, from the vendors' data sheets.
#: Matched in order against ``torch.cuda.get_device_name()``: more specific names first.
PEAK_BF16_TFLOPS: tuple[tuple[str, float], ...] = (
    ("H100 PCIe", 756.0),
    ("H100", 989.4),  # SXM
    ("H200", 989.4),
    ("A100", 312.0),
)


def peak_tflops(device_name: str) -> float | None:
    """The table's peak for a device name, or None when it is not in the table."""
    for key, value in PEAK_BF16_TFLOPS:
        if key in device_name:
            return value
    return None


def language_model_parameters(model: nn.Module) -> int:
    """Parameters of the language model and LM head (counted once when tied)."""
    seen: set[int] = set()
    count = 0
    for part in (model.model.language_model, model.lm_head):
        for parameter in part.parameters():
            if id(parameter) not in seen:
                seen.add(id(parameter))
                count += parameter.numel()
    return count


def model_flops_utilisation(tokens_per_s: float, parameters: int, devices: int, peak: float) -> float:
    """``6 · N · tokens/s`` over ``devices`` accelerators of ``peak`` TFLOP/s (tokens/s over the
    whole run, all ranks)."""
    if peak <= 0 or devices <= 0:
        raise ValueError(f"peak ({peak}) and devices ({devices}) must be positive")
    return 6.0 * parameters * tokens_per_s / (devices * peak * 1e12)


class RunLogger:
    """RUN/log.jsonl, TensorBoard under RUN/tb/ and the tqdm bar (rank 0 only); the throughput
    since the last logged step, on every rank."""

    def __init__(self, run_dir: Path, config: RunConfig, context: DistributedContext, model: torch.nn.Module,
                 start_step: int, resumed: bool):
        self.config, self.context = config, context
        self.enabled = context.is_main
        self.log_path = run_dir / "log.jsonl"
        self.writer = None
        self.bar = None
        self.peak_tflops = config.logging.peak_tflops
        if self.peak_tflops is None and context.device.type == "cuda":
            self.peak_tflops = peak_tflops(torch.cuda.get_device_name(context.device))
        self.lm_parameters = language_model_parameters(model)
        self.throughput = _Throughput()
        if not self.enabled:
            return
        truncate_log(self.log_path, start_step)
        if config.logging.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # A resumed run drops the events a stopped one wrote after its checkpoint.
            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1 if resumed else None)
        if config.logging.progress_bar:
            from tqdm import tqdm

            self.bar = tqdm(total=config.schedule.total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                            desc="train", file=sys.stderr)

    def step_done(self, result, state, *, log: bool, closed_loop: dict | None = None,
                  evaluation_s: float = 0.0) -> None:
        """After each optimizer step (``result``, a :class:`fnav_train.train.step.StepResult`, of the
        :class:`fnav_train.train.state.TrainingState` ``state``): the bar moves and, where ``log``,
        the step's line is written with ``closed_loop``'s figures. ``evaluation_s`` (the closed
        loop's time) is not training time. Collective where ``log``: every rank calls it."""
        self.throughput.add(result.global_samples, result.global_tokens, evaluation_s)
        if self.bar is not None:
            self.bar.update(1)
        if not log:
            return
        record = self._record(result, state, self.throughput.rates())
        if closed_loop is not None:
            record["closed_loop"] = closed_loop
        if self.enabled:
            self._write(record)

    def _record(self, result, state, rates: tuple[float, float]) -> dict:
        """The log line of a step: losses averaged over micro-batches and ranks. Collective."""
        context = self.context
        names = list(result.loss_sums)
        stacked = torch.stack([result.loss_sums[name] for name in names]) / self.config.train.grad_accumulation
        if context.several_ranks:
            dist.all_reduce(stacked)
            stacked = stacked / context.world_size
        losses = dict(zip(names, stacked.tolist()))
        objectives = self.config.objectives
        record = {
            "step": state.step,
            "epoch": state.stream.epoch,
            "samples_seen": state.progress["samples_seen"],
            "loss": losses.pop("total"),
            "losses": losses,
            "weighted_losses": {name: objectives.weight(name) * value for name, value in losses.items()},
            "lr": result.lrs,
            "grad_norm": _as_float(result.grad_norm),
            "samples_per_s": rates[0],
            "tokens_per_s": rates[1],
        }
        if self.config.logging.sample_indices:
            record["sample_indices"] = _gather(result.indices, context)
        if self.peak_tflops is not None:
            record["mfu"] = model_flops_utilisation(rates[1], self.lm_parameters, context.world_size,
                                                    self.peak_tflops)
        return record

    def _write(self, record: dict) -> None:
        append_text(self.log_path, json.dumps(record) + "\n")  # a whole line or none (a full disk)
        step = record["step"]
        if self.writer is not None:
            self.writer.add_scalar("loss/total", record["loss"], step)
            for name, value in record["losses"].items():
                self.writer.add_scalar(f"loss/{name}", value, step)
            for name, value in record["weighted_losses"].items():
                self.writer.add_scalar(f"loss_weighted/{name}", value, step)
            for name, value in record["lr"].items():
                self.writer.add_scalar(f"lr/{name}", value, step)
            self.writer.add_scalar("grad_norm", record["grad_norm"], step)
            self.writer.add_scalar("throughput/samples_per_s", record["samples_per_s"], step)
            self.writer.add_scalar("throughput/tokens_per_s", record["tokens_per_s"], step)
            if "mfu" in record:
                self.writer.add_scalar("throughput/mfu", record["mfu"], step)
            for name, value in (record.get("closed_loop") or {}).items():
                if name not in ("split", "episodes"):
                    self.writer.add_scalar(f"closed_loop/{name}", value, step)
        if self.bar is not None:
            postfix = {"loss": f"{record['loss']:.4g}"}
            postfix.update({name: f"{value:.4g}" for name, value in record["losses"].items()})
            postfix.update({"samples/s": f"{record['samples_per_s']:.3g}", "tok/s": f"{record['tokens_per_s']:.3g}"})
            if "mfu" in record:
                postfix["mfu"] = f"{record['mfu']:.1%}"
            self.bar.set_postfix(postfix, refresh=False)

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.bar is not None:
            self.bar.close()


class _Throughput:
    """Samples and tokens per second since the last logged step (the closed loop's time left out)."""

    def __init__(self):
        self.start, self.samples, self.tokens, self.paused = time.perf_counter(), 0, 0, 0.0

    def add(self, samples: int, tokens: int, paused_s: float = 0.0) -> None:
        self.samples += samples
        self.tokens += tokens
        self.paused += paused_s

    def rates(self) -> tuple[float, float]:
        elapsed = max(time.perf_counter() - self.start - self.paused, 1e-9)
        rates = (self.samples / elapsed, self.tokens / elapsed)
        self.start, self.samples, self.tokens, self.paused = time.perf_counter(), 0, 0, 0.0
        return rates


def _as_float(value: torch.Tensor) -> float:
    if hasattr(value, "full_tensor"):  # a DTensor (FSDP)
        value = value.full_tensor()
    return float(value)


def _gather(indices: list[int], context: DistributedContext) -> list[list[int]]:
    """Every rank's dataset indices of the step. Collective."""
    if not context.several_ranks:
        return [indices]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, indices)
    return gathered


def truncate_log(path: Path, last_step: int) -> None:
    """Drops log lines past ``last_step`` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip() and json.loads(line)["step"] <= last_step]
    write_text(path, "".join(f"{line}\n" for line in kept))
