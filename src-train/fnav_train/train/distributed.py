"""This process's place in a training job: joining the ``torchrun`` job (or running alone), which
attempt of it this is (torchrun ``--max-restarts``), the ranks' agreement to stop early (SIGTERM,
SIGINT), and what a rank does when another is gone. The model made ready for the job
(checkpointing, compile, DDP or FSDP) is :mod:`fnav_train.train.parallel`'s.

A rank that is gone: when a collective fails for want of a peer (gloo's connection reset or its
timeout, NCCL's errors), the ranks still there hold a roll call through the job's store (torchrun's
agent keeps it; it outlives the workers): each says it is there, and a rank that does not answer
is named, "its process ended" where it ran on this host and its process is gone, "did not answer"
otherwise (a hung rank, or one on another host). :func:`rank_lost` turns that into a
:class:`RankLostError` for the loop to raise.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from datetime import timedelta

import torch
import torch.distributed as dist

from fnav_train.errors import FnavTrainError, causes
from fnav_train.run.schema import ConfigError, RunConfig

#: The signals that stop a run at its next safe point (the end of a step, with a checkpoint).
STOP_SIGNALS = ("SIGTERM", "SIGINT")
#: After a collective failed: how long the ranks still there wait for each other's answer in the
#: roll call (a rank whose process is seen to end needs no wait; a hung one costs this much).
ROLL_CALL_S = 5.0
#: torchrun's run id when none was given (``--rdzv-id`` defaults to it): not unique to a job.
ANONYMOUS_RUN_ID = "none"


class RankLostError(FnavTrainError, RuntimeError):
    """Another rank of the job is gone (its process ended, or it stopped answering) and a
    collective failed for it: names the rank(s), where the run was, the newest complete checkpoint
    and how to continue. ``reporting_rank`` is the lowest rank still there, the one that prints it."""

    reporting_rank: int = 0


@dataclass
class DistributedContext:
    """This process's place in the run: rank, world size, device; ``group`` tells whether a
    process group is initialised (world size 1 without torchrun needs none, unless FSDP).
    ``restart``: torchrun's restart count (``TORCHELASTIC_RESTART_COUNT``: 0 on its first attempt
    and outside torchrun), of at most ``max_restarts``; ``job``: the torchrun job this attempt
    belongs to (:func:`torchrun_job`), None outside torchrun."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    group: bool
    restart: int = 0
    max_restarts: int = 0
    job: str | None = None
    timeout: timedelta = field(default_factory=lambda: timedelta(minutes=30))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def several_ranks(self) -> bool:
        """A process group with other ranks in it: collectives have something to exchange."""
        return self.group and self.world_size > 1

    def print(self, message: str) -> None:
        """A message for the user, once (rank 0), on stderr (the progress bar's stream)."""
        if self.is_main:
            print(f"fnav-train: {message}", file=sys.stderr, flush=True)

    def barrier(self) -> None:
        if self.group:
            dist.barrier()

    def broadcast(self, value):
        """Rank 0's ``value`` on every rank (collective)."""
        if not self.several_ranks:
            return value
        box = [value]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def close(self) -> None:
        if self.group and dist.is_initialized():
            dist.destroy_process_group()

    # -- a rank that is gone ----------------------------------------------------------------
    def _roll_call_key(self, kind: str, rank: int) -> str:
        return f"fnav/{kind}/attempt-{self.restart}/rank-{rank}"

    def register(self) -> None:
        """Puts this rank's host and process id in the job's store, for :meth:`roll_call`."""
        if self.several_ranks:
            store = dist.distributed_c10d._get_default_store()  # the store the process group joined through
            store.set(self._roll_call_key("process", self.rank), f"{socket.gethostname()} {os.getpid()}")

    def roll_call(self) -> RollCall:
        """After a collective failed: which ranks are still there. Each rank that calls it answers;
        a rank is counted gone when its process is seen to have ended (same host) or when it has
        not answered within :data:`ROLL_CALL_S` (or the timeout, if shorter)."""
        wait = min(ROLL_CALL_S, self.timeout.total_seconds())
        try:
            store = dist.distributed_c10d._get_default_store()
            store.set(self._roll_call_key("answer", self.rank), "here")
            deadline = time.monotonic() + wait
            host = socket.gethostname()
            gone: dict[int, str] = {}
            while True:
                answered = {rank for rank in range(self.world_size)
                            if store.check([self._roll_call_key("answer", rank)])}
                for rank in set(range(self.world_size)) - answered - set(gone):
                    key = self._roll_call_key("process", rank)
                    if store.check([key]):
                        where, pid = store.get(key).decode("utf-8").rsplit(" ", 1)
                        if where == host and _process_ended(int(pid)):
                            gone[rank] = "its process ended"
                if len(answered) + len(gone) >= self.world_size or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        except Exception as e:
            if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True" and self.rank != 0:
                # Outside torchrun's agent store rank 0 hosts the job's store: it went with it.
                return RollCall([self.rank], {0: "the job's store, which it hosted, went with it"})
            return RollCall([self.rank], {}, problem=f"{type(e).__name__}: {e}")
        for rank in set(range(self.world_size)) - answered - set(gone):
            gone[rank] = f"it did not answer within {wait:g} s"
        return RollCall(sorted(answered), dict(sorted(gone.items())))


@dataclass
class RollCall:
    """The ranks still there after a collective failed (``answered``) and those gone, with why
    (``gone``); ``problem``: why no roll call was possible, if it was not."""

    answered: list[int]
    gone: dict[int, str]
    problem: str | None = None


def _process_ended(pid: int) -> bool:
    """Whether process ``pid`` of this host has ended (gone, or a zombie its launcher has not reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:
        with open(f"/proc/{pid}/stat", encoding="utf-8") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return False


def torchrun_job() -> str | None:
    """The torchrun job this process is a worker of: its run id (``--rdzv-id``; ``--standalone``
    makes a fresh one), else, where it has the anonymous one, this host and the agent's process id
    (the agent lives across its restarts). None outside torchrun."""
    if "TORCHELASTIC_RESTART_COUNT" not in os.environ:
        return None
    run_id = os.environ.get("TORCHELASTIC_RUN_ID", ANONYMOUS_RUN_ID)
    if run_id and run_id != ANONYMOUS_RUN_ID:
        return run_id
    return f"{socket.gethostname()}, agent process {os.getppid()}"


def restart_store_warning(context: DistributedContext) -> str | None:
    """A warning for a job torchrun may restart (``--max-restarts``) through its shared rendezvous
    store: torch keeps the store over restarts, with the dead attempt's addresses in it, and a
    restarted worker can read one and fail to connect (pytorch/pytorch#135712; gloo on 2 ranks
    here: about one restart in three failed so). None when the job cannot meet it."""
    if context.max_restarts == 0 or os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":
        return None
    return ("torchrun --max-restarts with torch's shared rendezvous store (TORCHELASTIC_USE_AGENT_STORE): a restart "
            "can read the previous attempt's addresses there and fail to join (pytorch/pytorch#135712); start "
            "torchrun with TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 for restarts that join")


def init_distributed(config: RunConfig) -> DistributedContext:
    """Joins the torchrun job described by the environment, or runs as a single process; says so
    when torchrun may fail to restart it (:func:`restart_store_warning`)."""
    settings = config.distributed
    under_torchrun = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    rank = int(os.environ.get("RANK", 0)) if under_torchrun else 0
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if under_torchrun else 1
    local_rank = int(os.environ.get("LOCAL_RANK", 0)) if under_torchrun else 0
    wanted = config.train.device
    if wanted == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: cuda, but no GPU is visible (CUDA_VISIBLE_DEVICES?); use cpu or auto")
    if wanted == "cuda" or (wanted == "auto" and torch.cuda.is_available()):
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f"train.device: LOCAL_RANK {local_rank} has no GPU of its own "
                              f"({torch.cuda.device_count()} visible): start one process per GPU")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    backend = settings.backend
    if backend == "auto":
        backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl" and device.type != "cuda":
        raise ConfigError("distributed.backend: nccl needs GPUs, and none is visible; use gloo or auto")
    timeout = timedelta(minutes=settings.timeout_minutes)
    group = False
    if under_torchrun:
        dist.init_process_group(backend, timeout=timeout)
        group = True
    elif settings.strategy == "fsdp":
        # FSDP needs a process group even alone: one of size 1 needs no rendezvous.
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1, timeout=timeout)
        group = True
    context = DistributedContext(rank, world_size, local_rank, device, group,
                                 restart=int(os.environ.get("TORCHELASTIC_RESTART_COUNT", 0)),
                                 max_restarts=int(os.environ.get("TORCHELASTIC_MAX_RESTARTS", 0)),
                                 job=torchrun_job(), timeout=timeout)
    context.register()
    warning = restart_store_warning(context)
    if warning is not None:
        context.print(warning)
    return context


# ------------------------------------------------------------------------------- a rank gone
def collective_failure(error: BaseException) -> str | None:
    """The communication error behind ``error`` (torch's ``DistError``s, NCCL's among them, and
    gloo's transport errors: a connection reset by a peer that ended, or its timeout), as one
    line; None when ``error`` is something else."""
    for cause in causes(error):
        text = str(cause).strip()
        if isinstance(cause, dist.DistError) or (isinstance(cause, RuntimeError) and "gloo/transport" in text):
            line = text.splitlines()[0] if text else type(cause).__name__
            line = line.split("] ", 1)[1] if line.startswith("[") and "] " in line else line  # gloo's source line
            return line.split(". ", 1)[0]  # gloo adds advice to check the other rank's logs
    return None


def rank_lost(context: DistributedContext, failure: str, where: str, checkpoint: str | None, run_dir) -> RankLostError:
    """The error for a collective of ``where`` ("step 5", ...) that failed with ``failure``
    (:func:`collective_failure`): the roll call's result, the newest complete ``checkpoint`` and
    how the run continues (torchrun restarts it by itself while it has restarts left)."""
    roll = context.roll_call()
    if len(roll.gone) == 1:
        (rank, why), = roll.gone.items()
        what = f"rank {rank} of {context.world_size} is gone ({why})"
    elif roll.gone:
        what = (f"ranks {', '.join(map(str, roll.gone))} of {context.world_size} are gone ("
                + "; ".join(f"{rank}: {why}" for rank, why in roll.gone.items()) + ")")
    else:
        why = f": {roll.problem}" if roll.problem else ""
        what = f"a rank of {context.world_size} is gone (no roll call could say which{why})"
    saved = f"the newest complete checkpoint is {checkpoint}" if checkpoint else "there is no complete checkpoint yet"
    if context.restart < context.max_restarts:
        then = (f"torchrun restarts the job from it (restart {context.restart + 1} of at most "
                f"{context.max_restarts}); where it cannot, continue with: fnav-train resume {run_dir}")
    else:
        then = f"continue with: fnav-train resume {run_dir}"
    error = RankLostError(f"{what}: rank {context.rank}'s collective in {where} failed ({failure}); {saved}; {then}")
    error.reporting_rank = min(roll.answered) if roll.answered else context.rank
    return error


# ------------------------------------------------------------------------------- stopping
def exit_status(signum: int) -> int:
    """A command's exit status after stopping for signal ``signum``: 128 + its number, as a shell
    reports a process a signal ended (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + signum


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class StopRequest:
    """SIGTERM (a scheduler's preemption notice) or SIGINT (Ctrl-C): stop at the next safe point
    (``safe_point`` says where, in the line printed when the signal comes: for training, the end of
    the step, with a checkpoint). A second SIGINT interrupts at once, as it would without this
    (``KeyboardInterrupt``). Installed while a command runs (``with StopRequest() as stop``;
    leaving it puts the previous handlers back); a signal that was ignored stays ignored."""

    def __init__(self, safe_point: str = "the end of this step, with a checkpoint"):
        self.safe_point = safe_point
        self.signal: int | None = None
        self.previous: dict[int, object] = {}
        for name in STOP_SIGNALS:
            number = getattr(signal, name, None)
            if number is None or signal.getsignal(number) is signal.SIG_IGN:
                continue
            try:
                previous = signal.signal(number, self._handle)
            except ValueError:  # not the main thread
                continue
            self.previous[number] = signal.SIG_DFL if previous is None else previous  # None: not set from Python

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def _handle(self, signum, frame) -> None:
        if self.signal is None:
            self.signal = signum
        again = ""
        if signum == signal.SIGINT:
            signal.signal(signum, self.previous[signum])  # the next Ctrl-C does what it did before
            again = " (Ctrl-C again stops at once, without it)"
        # os.write: a handler may run inside a print to stderr, whose buffer refuses a second writer.
        os.write(2, f"fnav-train: {signal_name(signum)}: stopping at {self.safe_point}{again}\n".encode())

    def agreed(self, context: DistributedContext) -> int | None:
        """The signal any rank was asked to stop by, or None (collective: every rank calls it each
        step)."""
        if not context.several_ranks:
            return self.signal
        flag = torch.tensor([float(self.signal or 0)], device=context.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return int(flag.item()) or None

    def restore(self) -> None:
        for number, handler in self.previous.items():
            signal.signal(number, handler)
        self.previous = {}

    def __enter__(self) -> StopRequest:
        return self

    def __exit__(self, *exc) -> None:
        self.restore()
