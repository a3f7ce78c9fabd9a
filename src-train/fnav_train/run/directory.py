"""A run's directory: started once (its ``config.yaml`` written, an existing run refused unless
resumed or restarted by the torchrun job that started it), and read back (``read_run_config``).

The run directory::

    RUN/config.yaml            the resolved config (every field)
    RUN/torchrun-job           the torchrun job that started it, where one did
    RUN/tokenizer.json         the run's own tokenizer (data.tokenizer: tiny; fnav_train.run.tokenizer)
    RUN/log.jsonl, RUN/tb/     the log (fnav_train.train.logger)
    RUN/checkpoints/           (fnav_train.run.checkpoints)
"""

from __future__ import annotations

from pathlib import Path

from fnav_train.atomic import write_text
from fnav_train.run.loading import load_run_config, save_run_config
from fnav_train.run.schema import ConfigError, RunConfig

__all__ = ["CONFIG_NAME", "TORCHRUN_JOB_NAME", "read_run_config", "start_run_directory"]

#: The resolved config a run directory holds (every setting the run used).
CONFIG_NAME = "config.yaml"
#: The file of a run started under torchrun that names its job
#: (:func:`fnav_train.train.distributed.torchrun_job`): a restart of that job continues the run.
TORCHRUN_JOB_NAME = "torchrun-job"


def read_run_config(run_dir: str | Path) -> RunConfig:
    """``RUN/config.yaml``, validated (not its paths: see :func:`fnav_train.run.paths.check_model_paths`)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ConfigError(f"{run}: no such run directory")
    path = run / CONFIG_NAME
    if not path.is_file():
        raise ConfigError(f"{run}: not a run directory (no {CONFIG_NAME}); start one with `fnav-train train`")
    return load_run_config(path)


def start_run_directory(config: RunConfig, run_dir: Path, context, *, resume: bool) -> bool:
    """Makes ``run_dir`` and writes its ``config.yaml`` (rank 0), refusing a directory that holds
    a run already unless ``resume``. One exception: torchrun ``--max-restarts`` re-launches every
    worker with the same ``train`` command, so a restart (``context.restart`` > 0) of the torchrun
    job that started the run (``RUN/`` :data:`TORCHRUN_JOB_NAME`) continues it from its newest
    checkpoint, said so; a restart of another job (a rerun of ``train`` into a used ``--out``) is
    refused as any start is. Returns whether the run continues from its checkpoints. Collective: rank 0 decides and
    ``context`` (a :class:`fnav_train.train.distributed.DistributedContext`) tells every rank."""
    refusal, restarted = context.broadcast(_existing_run(run_dir, context) if context.is_main and not resume
                                           else (None, None))
    if refusal is not None:
        raise ConfigError(refusal)
    if restarted is not None:
        context.print(restarted)
        resume = True
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_run_config(config, run_dir / CONFIG_NAME)
            if context.job is not None:
                write_text(run_dir / TORCHRUN_JOB_NAME, context.job + "\n")
    context.barrier()
    return resume


def _existing_run(run_dir: Path, context) -> tuple[str | None, str | None]:
    """For ``train`` into ``run_dir``: (why it is refused, None), (None, the line saying a torchrun
    restart continues it), or (None, None) for a new run."""
    if not (run_dir / CONFIG_NAME).exists():
        return None, None
    refusal = (f"{run_dir}: already holds a run ({CONFIG_NAME}); continue it with `fnav-train resume {run_dir}`, "
               "or choose a new --out")
    if context.restart == 0:
        return refusal, None
    try:
        started_by = (run_dir / TORCHRUN_JOB_NAME).read_text(encoding="utf-8").strip()
    except OSError:
        started_by = None
    if started_by != context.job:
        other = f"job {started_by}" if started_by else "no torchrun job (no torchrun-job file)"
        return (f"{refusal} (this is restart {context.restart} of torchrun job {context.job}; the run was started "
                f"by {other})"), None
    return None, (f"torchrun restart {context.restart} of at most {context.max_restarts} (job {context.job}): "
                  f"continuing {run_dir} from its newest complete checkpoint")
