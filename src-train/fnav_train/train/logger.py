"""A run's log: ``RUN/log.jsonl`` (one JSON line per logged step), TensorBoard scalars under
``RUN/tb/`` and the progress bar; rank 0 writes them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from fnav_train.run.config import RunConfig
from fnav_train.train.distributed import DistributedContext


class RunLogger:
    """RUN/log.jsonl, TensorBoard under RUN/tb/ and the tqdm bar; rank 0 only."""

    def __init__(self, run_dir: Path, config: RunConfig, context: DistributedContext, start_step: int,
                 resumed: bool):
        self.enabled = context.is_main
        self.log_path = run_dir / "log.jsonl"
        self.writer = None
        self.bar = None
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

    def step_done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def log(self, record: dict) -> None:
        if not self.enabled:
            return
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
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

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.bar is not None:
            self.bar.close()


def truncate_log(path: Path, last_step: int) -> None:
    """Drops log lines past ``last_step`` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip() and json.loads(line)["step"] <= last_step]
    path.write_text("".join(f"{line}\n" for line in kept), encoding="utf-8")
