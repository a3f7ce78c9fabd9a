"""The robot inference server (``fnav-train serve MODEL_DIR``): FutureNav over HTTP, one episode per robot.

The paper deploys the policy on a legged robot whose camera streams to a GPU server; this is that
server. It loads one exported model (``fnav-train export``: ``config.json`` + safetensors +
``tokenizer.json``, read with :func:`fnav_train.model.export.load_exported`) and one
:class:`fnav_train.serve.agent.FutureNavAgent` that steps an episode per robot (a *session*,
:class:`fnav_train.serve.agent.AgentEpisode`), so each robot has its own frame history and
streamed spatial cache. The protocol, all JSON except the frames::

    POST   /sessions               {"instruction": str, "episode_id"?: str|int}
                                   -> 201 {"session": id, "step": 0, "episode_id", "max_steps"}
    POST   /sessions/{id}/frames   body: one RGB frame, JPEG or PNG bytes (Content-Type image/jpeg|png)
                                   -> 200 {"action": 0..3, "action_name", "step", "done", "latency_ms", "text"}
    DELETE /sessions/{id}          -> 200 {"session": id, "steps": n}
    GET    /health                 -> 200 {"model", "device", "sessions", "max_sessions", "kept_bytes",
                                           "max_batch", "batch_window_ms", "batches", ...}

``step`` counts the frames the episode has seen; ``done`` is true when the action is STOP (past
``max_steps`` frames the agent always says STOP, as the released agent does); ``latency_ms`` is
the server's time from the whole frame received to the action (checking it, waiting for the
model behind other robots' steps, the batch that answers it); ``text`` is the policy's raw answer. Every error is
JSON ``{"error": message}``: 400 a bad request (no instruction, one over ``max_instruction_bytes``
or ``max_instruction_tokens``, JSON nested too deeply, an empty or undecodable frame, a frame of
another size than the session's first, one too flat or narrow for the model
(:meth:`FutureNavAgent.frame_problem`) or one the pixel path cannot use), 401 a missing or wrong
bearer token (when the server has one), 404 an unknown or expired session, 408 a body not received
within ``body_timeout`` seconds, 409 a frame after STOP, or a frame or DELETE while the session's
previous frame is still being answered, 413 a frame over ``max_frame_bytes`` or a JSON body over
``MAX_JSON_BYTES``, 415 a body that declares a non-image type, 503 all ``max_sessions`` sessions
in use, or a frame that waited for the model over ``queue_timeout`` seconds (it was not used).
Nothing a request sends changes a session unless it is answered 200.

With a ``token`` (``fnav-train serve --token``, or ``FNAV_SERVE_TOKEN``) every route needs
``Authorization: Bearer TOKEN``; a server listening on anything but loopback must have one.

The model runs in one worker thread (:class:`concurrent.futures.ThreadPoolExecutor` with one
worker) and answers the sessions' frames together, as inference engines batch concurrent
requests: frames waiting for the model are answered in one batched model call
(:meth:`FutureNavAgent.act_batch`, the batched closed loop's: one vision-tower call per frame
size, one left-padded language-model batch), up to ``max_batch`` frames, first come first
served. When the model is free, the first frame waits at most ``batch_window`` seconds for the
frames the server expects within it, and for no other: a session's next frame is expected as
long after its last answer as its last frame came after the answer before (robots answered
together post their next frames together, milliseconds apart; a robot streaming at a camera's
rate, a frame period later), a frame whose body is arriving, and a new session's first frame.
So a lone robot waits for nothing, and a late robot holds a batch back at most the window.
Frames that arrive while a batch runs make the next one. Each session's answers are those it
gets served alone; a frame the pixel path refuses (its bytes do not decode, or its geometry
cannot be used) is answered 400 and the rest of its batch in one call again, and a batch the model fails on is
answered one frame at a time, so one session's failure is its own and the others are as they
were. A session has at most one frame in flight (409 otherwise), so at most
``max_sessions`` frames wait and a robot waits at most ``ceil(max_sessions / max_batch)`` batches;
instructions are bounded, so a batch is too. ``GET /health`` counts the model calls by batch
size (``batches``). On shutdown (SIGINT, SIGTERM) queued frames are dropped and only the running
batch is finished. A frame's bytes are checked on arrival as the build checks frames (format,
size, truncation: :func:`frame_size`, microseconds) and decoded once, in its batch, by fnav-data's
native path, the one that decodes the training shards' frames. A session keeps each frame's
JPEG/PNG bytes as sent and the vision-tower output of at most ``max_encoded_frames`` frames
(default ``max_history + 1``, one prompt's), encoding a frame again from its bytes when a later
prompt shows it; spatial features are kept only while a prompt can use them (the released fusion:
the newest frame's; per-frame features of each frame alone: as the vision output; streamed per-
frame features, which cannot be made again: while the history rule can still show their frame).
``GET /health`` reports the bytes kept (``kept_bytes``).
Sessions idle for ``session_timeout`` seconds
expire: a periodic sweep drops them, and a session found idle too long on access is dropped there
too; either way it then answers 404 "expired".

Why one module of ~640 lines: the routes, the sessions they share and the limits that guard
them (frame size, session count, idle expiry) are one protocol; the agent and inference it
drives are modules of their own.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from aiohttp import web
from fnav_data._core import DEFAULT_PROMPT
from fnav_data.text import DEFAULT_SYSTEM_PROMPT

from fnav_train.actions import ACTION_NAMES, STOP
from fnav_train.serve.agent import MAX_STEPS, AgentEpisode, FutureNavAgent
from fnav_train.serve.memory import heap_usage, hold_mmap_threshold, resident_bytes
from fnav_train.errors import FnavTrainError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_MAX_FRAME_BYTES = 8 * 2**20
DEFAULT_SESSION_TIMEOUT = 300.0
DEFAULT_MAX_SESSIONS = 64
#: A navigation instruction, in UTF-8 bytes and in tokens: RxR's longest are ~4 KB and ~900
#: tokens; the prompt must still fit the model's context with its history frames.
DEFAULT_MAX_INSTRUCTION_BYTES = 16 * 1024
DEFAULT_MAX_INSTRUCTION_TOKENS = 1536
#: The JSON body of POST /sessions.
MAX_JSON_BYTES = 64 * 1024
#: Seconds to receive a request body (a client trickling its body holds its session no longer).
DEFAULT_BODY_TIMEOUT = 30.0
#: A frame still waiting for the model after this many seconds is answered 503, unused.
DEFAULT_QUEUE_TIMEOUT = 60.0
#: The most frames one model call answers (bench/bench_serve.py: 16 robots in one batch).
DEFAULT_MAX_BATCH = 16
#: The most seconds the first frame waits, the model being free, for frames expected to join its
#: batch: a fleet answered together posts its next frames a few ms apart (bench/bench_serve.py on
#: 2 shared cores: 5 ms split 16 robots' frames into two batches in some runs, 10 ms in none).
DEFAULT_BATCH_WINDOW = 0.010
#: Threads that decode and resize a batch's frames for the model (the model waits meanwhile).
DEFAULT_PIXEL_THREADS = min(8, os.cpu_count() or 1)
#: Where ``fnav-train serve`` reads the bearer token when ``--token`` is not given.
TOKEN_ENVIRONMENT = "FNAV_SERVE_TOKEN"
#: How much of an instruction the log shows.
_LOGGED_INSTRUCTION_CHARS = 120
#: Larger frames are refused before decoding (a small JPEG can claim a huge size); 4096x4096.
MAX_FRAME_PIXELS = 4096 * 4096
#: Content types a frame may declare (the bytes decide the format; these only rule out mistakes).
FRAME_CONTENT_TYPES = ("image/jpeg", "image/png", "application/octet-stream")
#: Remembered ids of expired sessions, so they answer "expired" rather than "unknown".
_EXPIRED_IDS_KEPT = 4096

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- errors
class ServeError(FnavTrainError):
    """A request the server refuses; ``status`` is the HTTP status it answers with."""

    status = 400


class BadRequest(ServeError):
    status = 400


class Unauthorized(ServeError):
    status = 401


class SessionNotFound(ServeError):
    status = 404


class RequestTimeout(ServeError):
    status = 408


class SessionConflict(ServeError):
    status = 409


class FrameTooLarge(ServeError):
    status = 413


class UnsupportedMediaType(ServeError):
    status = 415


class ModelBusy(ServeError):
    status = 503


class ServerFull(ServeError):
    status = 503


# ----------------------------------------------------------------------------- frames
def frame_size(data: bytes, *, max_pixels: int = MAX_FRAME_PIXELS) -> tuple[int, int]:
    """The ``(width, height)`` of one JPEG or PNG frame, from its bytes checked as the build checks
    frames, without decoding them (a few microseconds: the server decodes a frame once, in its
    batch): a truncated file, or a JPEG whose header claims far more pixels than its bytes can
    hold, is refused. Raises :class:`BadRequest` naming what is wrong with the bytes."""
    from fnav_data.errors import ImageError
    from fnav_data.pixels import check_image

    if not data:
        raise BadRequest("the body is empty: send one frame as JPEG or PNG bytes")
    try:
        _, width, height = check_image(data)
    except ImageError as error:
        raise _undecodable(data, error) from None
    if width * height > max_pixels:
        raise BadRequest(f"the frame is {width}x{height}, more than {max_pixels} pixels")
    return width, height


def decode_frame(data: bytes, *, max_pixels: int = MAX_FRAME_PIXELS) -> np.ndarray:
    """One JPEG or PNG frame as RGB uint8 ``[H, W, 3]`` (grey frames to RGB, transparency over
    white), decoded by fnav-data's native path, the one that decodes the training shards' frames
    (and the model's pixels), after :func:`frame_size`'s checks. Raises :class:`BadRequest`."""
    from fnav_data.errors import ImageError
    from fnav_data.pixels import decode_rgb

    frame_size(data, max_pixels=max_pixels)
    try:
        return decode_rgb(data)
    except ImageError as error:
        raise _undecodable(data, error) from None


def _undecodable(data: bytes, error) -> BadRequest:
    """The refusal of one frame's bytes, from the ``fnav_data.ImageError`` of checking or decoding them."""
    reason = error.reason
    if "unknown magic bytes" in reason:
        return BadRequest(f"the body ({len(data)} bytes, starting {data[:8]!r}) is not a JPEG or PNG image")
    return BadRequest(f"the image ({len(data)} bytes) could not be decoded: {reason}")


# ----------------------------------------------------------------------------- sessions
@dataclass
class RobotSession:
    """One robot's episode (the server's agent steps it) and when it was last used (``time.monotonic``)."""

    id: str
    episode: AgentEpisode
    instruction: str
    episode_id: str | int | None
    last_used: float
    busy: bool = False  # a frame is being answered
    stopped_at: int | None = None  # the step that returned STOP
    frame_size: tuple[int, int] | None = None  # (width, height) of its first frame, which every frame keeps
    # When its frames come, for the batch window (time.monotonic): its last answer (or its opening),
    # the seconds from that to its next frame's request, and when the frame now arriving began.
    answered_at: float = field(default_factory=time.monotonic)
    reply_gap: float = 0.0
    frame_started: float = 0.0

    def frame_begins(self, now: float) -> None:
        """A frame's request for this session began at ``now``."""
        self.frame_started, self.reply_gap = now, max(0.0, now - self.answered_at)

    def next_frame_at(self) -> float:
        """When its next frame began arriving, if it has since its last answer; else when it is
        expected to: as long after that answer as the last frame came after the answer before
        (robots answered together send their next frames together; a robot streaming at a
        camera's rate, a frame period after its answer)."""
        if self.frame_started > self.answered_at:
            return self.frame_started
        return self.answered_at + self.reply_gap

    @property
    def steps(self) -> int:
        return self.episode.step

    @property
    def texts(self) -> list[str]:
        """The policy's raw answer at each step."""
        return self.episode.texts

    def kept_bytes(self) -> int:
        return self.episode.nbytes()


@dataclass
class FrameStep:
    """One frame waiting for the model: its session, its pixels (``rgb``, uint8 ``[H, W, 3]``)
    or the JPEG/PNG bytes it came as (``encoded``; the batch decodes them) or both, and when it
    started waiting (``time.monotonic``)."""

    session: RobotSession
    rgb: np.ndarray | None = None
    encoded: bytes | None = None
    queued_at: float | None = None
    size: tuple[int, int] = field(init=False)  # (width, height)

    def __post_init__(self) -> None:
        if self.rgb is not None:
            self.size = (self.rgb.shape[1], self.rgb.shape[0])
        elif self.encoded is not None:
            self.size = frame_size(self.encoded)
        else:
            raise ValueError("a frame step needs its pixels or its encoded bytes")


class RobotServer:
    """One loaded model, one shared prompt tokenizer and action vocabulary, and a session per robot.

    Args:
        model: a :class:`fnav_train.model.futurenav.FutureNavModel`, already on its device.
        tokenizer: a ``fnav_data.text.ChatTokenizer`` (or what it takes: a ``tokenizer.json``
            path, a ``tokenizers.Tokenizer``); built once and shared by every session's agent.
        vocabulary: the :class:`fnav_train.serve.inference.ActionVocabulary` (default: from ``tokenizer``).
        model_dir: where the model came from (reported by ``/health``).
        session_timeout: seconds a session may sit idle before it expires.
        max_sessions: sessions open at once; more are refused (503).
        max_batch: the most frames answered in one model call.
        batch_window: the most seconds the first frame waits, the model being free, for frames
            expected to join it (:meth:`StepBatcher._expected_until`).
        max_steps: the agent's step limit (STOP from that many frames on).
        max_instruction_bytes, max_instruction_tokens: the longest instruction a session takes.
        system_prompt: the prompt's system turn when ``tokenizer`` is not a ``ChatTokenizer``
            (default: the released one; ``None`` for a model trained without one, as the
            built-in world's recipe is).
        user_template: the user text after the images, as the run's ``data.user_template``
            (default: the released one; ``{step}`` for a model whose prompt shows the step).
        agent_options: more :class:`FutureNavAgent` settings (``max_history``, ``min_pixels``,
            ``max_pixels``, ``vggt_width``, ``max_new_tokens``, ``threads``, ...).
            ``max_encoded_frames`` defaults to ``max_history + 1`` here: a session keeps its
            frames' JPEG/PNG bytes and the vision output of one prompt's frames, whatever the
            episode's length; ``threads`` (the pixel path's, for a batch's frames) to
            :data:`DEFAULT_PIXEL_THREADS`.
    """

    def __init__(
        self,
        model,
        tokenizer,
        *,
        vocabulary=None,
        model_dir: str | Path | None = None,
        session_timeout: float = DEFAULT_SESSION_TIMEOUT,
        queue_timeout: float = DEFAULT_QUEUE_TIMEOUT,
        max_sessions: int = DEFAULT_MAX_SESSIONS,
        max_batch: int = DEFAULT_MAX_BATCH,
        batch_window: float = DEFAULT_BATCH_WINDOW,
        max_steps: int = MAX_STEPS,
        max_instruction_bytes: int = DEFAULT_MAX_INSTRUCTION_BYTES,
        max_instruction_tokens: int = DEFAULT_MAX_INSTRUCTION_TOKENS,
        clock: Callable[[], float] = time.monotonic,
        system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
        user_template: str = DEFAULT_PROMPT,
        **agent_options,
    ) -> None:
        from fnav_data.text import ChatTokenizer

        from fnav_train.serve.inference import ActionVocabulary

        if session_timeout <= 0 or queue_timeout <= 0 or max_sessions < 1 or max_steps < 0:
            raise ValueError(f"need session_timeout > 0, queue_timeout > 0, max_sessions >= 1 and max_steps >= 0; got "
                             f"{session_timeout}, {queue_timeout}, {max_sessions}, {max_steps}")
        if max_batch < 1 or not batch_window >= 0:
            raise ValueError(f"need max_batch >= 1 and batch_window >= 0; got {max_batch}, {batch_window}")
        if max_instruction_bytes < 1 or max_instruction_tokens < 1:
            raise ValueError(f"need max_instruction_bytes and max_instruction_tokens >= 1; got "
                             f"{max_instruction_bytes}, {max_instruction_tokens}")
        self.max_instruction_bytes = int(max_instruction_bytes)
        self.max_instruction_tokens = int(max_instruction_tokens)
        self.model = model.eval()
        self.chat = (tokenizer if isinstance(tokenizer, ChatTokenizer)
                     else ChatTokenizer(tokenizer, system_prompt=system_prompt, user_template=user_template))
        if vocabulary is None:
            vocabulary = ActionVocabulary.from_chat(self.chat)
        self.vocabulary = vocabulary
        self.model_dir = None if model_dir is None else str(model_dir)
        self.device = next(model.parameters()).device
        self.session_timeout = float(session_timeout)
        self.queue_timeout = float(queue_timeout)
        self.max_sessions = int(max_sessions)
        self.max_steps = int(max_steps)
        self.max_batch = int(max_batch)
        self.batch_window = float(batch_window)
        from fnav_data import _core

        history = agent_options.get("max_history", _core.DEFAULT_MAX_HISTORY)
        self.agent_options = {"max_encoded_frames": history + 1, "threads": DEFAULT_PIXEL_THREADS, **agent_options}
        # One agent steps every session's episode: the sessions share its settings and batches.
        self.agent = FutureNavAgent(self.model, self.chat, vocabulary=self.vocabulary, max_steps=self.max_steps,
                                    device=self.device, **self.agent_options)
        self.clock = clock
        self.sessions: dict[str, RobotSession] = {}
        self._expired: OrderedDict[str, float] = OrderedDict()  # id -> idle seconds when it expired
        # One worker: one model, so batches are serialised; the event loop never runs the model.
        self.model_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fnav-model")
        self._batch_sizes: Counter[int] = Counter()  # model calls by frames answered; written by the model thread
        self._batch_sizes_lock = threading.Lock()
        self.split_batches = 0  # batches the model failed on, answered again a frame at a time

    @classmethod
    def from_model_dir(cls, model_dir: str | Path, *, device="cpu", tokenizer: str | Path | None = None,
                       **settings) -> RobotServer:
        """Loads an exported model directory onto ``device``. ``tokenizer``: a ``tokenizer.json``
        (default: the one in ``model_dir``, which ``fnav-train export`` writes). The prompt is the
        one the export keeps (the run's), unless ``settings`` name ``system_prompt`` or
        ``user_template``; a released checkpoint's is the released one."""
        import torch

        from fnav_train.model.export import exported_prompt, load_exported

        model_dir = Path(model_dir)
        if not model_dir.is_dir():
            raise FileNotFoundError(f"{model_dir} is not a directory (an export: fnav-train export RUN OUT)")
        if tokenizer is None:
            tokenizer = model_dir / "tokenizer.json"
            if not tokenizer.is_file():
                raise FileNotFoundError(f"no tokenizer.json in {model_dir}: export with --assets-from DIR, or name "
                                        "one with --tokenizer FILE")
        elif not Path(tokenizer).is_file():
            raise FileNotFoundError(f"tokenizer {tokenizer} does not exist")
        model, _ = load_exported(model_dir)
        model = model.to(torch.device(device))
        settings = {**exported_prompt(model_dir), **settings}  # the prompt it trained with, unless told
        return cls(model, tokenizer if not isinstance(tokenizer, Path) else str(tokenizer), model_dir=model_dir,
                   **settings)

    def close(self) -> None:
        """Drops every session and stops the model thread: queued steps are dropped, the running
        one is finished (a shutdown takes at most one step)."""
        self.sessions.clear()
        self.model_executor.shutdown(wait=True, cancel_futures=True)

    # -- sessions -----------------------------------------------------------------------------

    def open_session(self, instruction: str, episode_id: str | int | None = None) -> RobotSession:
        if not isinstance(instruction, str) or not instruction.strip():
            raise BadRequest('"instruction" must be a non-empty string (the navigation instruction)')
        if episode_id is not None and (not isinstance(episode_id, str | int) or isinstance(episode_id, bool)):
            raise BadRequest(f'"episode_id" must be a string or an integer, got {type(episode_id).__name__}')
        if isinstance(episode_id, str) and len(episode_id) > 256:
            raise BadRequest(f'"episode_id" is {len(episode_id)} characters, more than 256')
        self._check_instruction_length(instruction)
        if len(self.sessions) >= self.max_sessions:
            self.expire_idle()
        if len(self.sessions) >= self.max_sessions:
            raise ServerFull(f"all {self.max_sessions} sessions are in use; DELETE a finished one or retry later "
                             f"(idle sessions expire after {self.session_timeout:g} s)")
        session_id = secrets.token_hex(8)
        session = RobotSession(session_id, self.agent.start(instruction, episode_id), instruction, episode_id,
                               last_used=self.clock())
        self.sessions[session_id] = session
        return session

    def _check_instruction_length(self, instruction: str) -> None:
        size = len(instruction.encode("utf-8", errors="surrogatepass"))
        if size > self.max_instruction_bytes:
            raise BadRequest(f'"instruction" is {size} bytes, more than the limit of {self.max_instruction_bytes}')
        tokens = len(self.chat.tokenizer.encode(instruction, add_special_tokens=False).ids)
        if tokens > self.max_instruction_tokens:
            raise BadRequest(f'"instruction" is {tokens} tokens, more than the limit of {self.max_instruction_tokens}')

    def session(self, session_id: str) -> RobotSession:
        """The open session ``session_id``; one idle past the timeout expires here."""
        session = self.sessions.get(session_id)
        if session is not None and self._idle_too_long(session, self.clock()):
            self._expire(session, self.clock())
            session = None
        if session is None:
            idle = self._expired.get(session_id)
            if idle is not None:
                raise SessionNotFound(f"session {session_id} expired after {idle:.1f} s idle (the limit is "
                                      f"{self.session_timeout:g} s); POST /sessions to start again")
            raise SessionNotFound(f"no session {session_id}; POST /sessions to start one")
        return session

    def close_session(self, session_id: str) -> RobotSession:
        session = self.session(session_id)
        if session.busy:
            raise SessionConflict(f"session {session_id} is answering a frame; DELETE it once the action is back")
        del self.sessions[session_id]
        return session

    def expire_idle(self) -> list[str]:
        """Drops the sessions idle past the timeout; returns their ids."""
        now = self.clock()
        stale = [s for s in self.sessions.values() if self._idle_too_long(s, now)]
        for session in stale:
            self._expire(session, now)
        return [s.id for s in stale]

    def _idle_too_long(self, session: RobotSession, now: float) -> bool:
        return not session.busy and now - session.last_used > self.session_timeout

    def _expire(self, session: RobotSession, now: float) -> None:
        del self.sessions[session.id]
        self._expired[session.id] = now - session.last_used
        while len(self._expired) > _EXPIRED_IDS_KEPT:
            self._expired.popitem(last=False)
        log.info("session %s expired after %.1f s idle (%d steps)", session.id, now - session.last_used, session.steps)

    # -- one step -----------------------------------------------------------------------------

    def check_frame(self, session: RobotSession, size: tuple[int, int]) -> None:
        """Refuses a frame of another size (``(width, height)``) than the session's first: its
        prompt could not hold both; and one the model cannot take (:meth:`FutureNavAgent.frame_problem`)."""
        problem = self.agent.frame_problem(*size)
        if problem is not None:
            raise BadRequest(f"the frame cannot be used: {problem}")
        if session.frame_size is not None and size != session.frame_size:
            raise BadRequest(f"the frame is {size[0]}x{size[1]}, but session {session.id}'s frames are "
                             f"{session.frame_size[0]}x{session.frame_size[1]} (its first frame's size); send every "
                             "frame of an episode at one size")

    def act(self, session: RobotSession, rgb: np.ndarray | None, encoded: bytes | None = None, *,
            queued_at: float | None = None) -> int:
        """The session's action for ``rgb`` alone (blocking: run it on :attr:`model_executor`); see
        :meth:`act_many`, whose refusal it raises."""
        outcome = self.act_many([FrameStep(session, rgb, encoded, queued_at)])[0]
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    def act_many(self, steps: list[FrameStep]) -> list[int | Exception]:
        """Each step's action, or the error it is answered with, in one batched model call where
        they can share one (blocking: run it on :attr:`model_executor`; the steps are of different
        sessions). A frame is decoded from its ``encoded`` bytes when given (the session keeps
        them). One that waited for the model (since ``queued_at``, on ``time.monotonic``) over
        ``queue_timeout`` seconds is a :class:`ModelBusy`, one of another size than its session's
        first or that the pixel path cannot use a :class:`BadRequest`; a refused step leaves its
        session as it was, and the others are answered as if it had not been sent."""
        outcomes: list[int | Exception | None] = [None] * len(steps)
        now, usable = time.monotonic(), []
        for index, step in enumerate(steps):
            waited = 0.0 if step.queued_at is None else now - step.queued_at
            try:
                if waited > self.queue_timeout:
                    raise ModelBusy(f"the frame waited {waited:.1f} s for the model (busy with other robots' "
                                    f"steps), over the queue timeout of {self.queue_timeout:g} s; it was not used: "
                                    "send it again")
                self.check_frame(step.session, step.size)
            except ServeError as error:
                outcomes[index] = error
            else:
                usable.append(index)
        for index, outcome in zip(usable, self._answer([steps[index] for index in usable])):
            outcomes[index] = outcome
        return outcomes  # type: ignore[return-value]

    def _answer(self, steps: list[FrameStep]) -> list[int | Exception]:
        """One model call for ``steps`` (the agent puts every episode back as it was when a call
        raises): a frame the pixel path refuses is answered 400 and the others in one call again;
        if the model fails, each step alone, so that a failure is only the failing step's."""
        from fnav_data import ImageError

        if not steps:
            return []
        try:
            actions = self.agent.act_batch([step.session.episode for step in steps], [step.rgb for step in steps],
                                           [step.encoded for step in steps])
        except Exception as error:
            refused = error.image if isinstance(error, ImageError) else None
            if isinstance(error, ImageError) and len(steps) == 1:
                refused = 0
            if refused is not None and 0 <= refused < len(steps):
                width, height = steps[refused].size
                others = self._answer(steps[:refused] + steps[refused + 1:])
                return [*others[:refused], BadRequest(f"the frame ({width}x{height}) cannot be used: {error.reason}"),
                        *others[refused:]]
            if len(steps) > 1:  # the model failed, or a refused frame it could not name: each alone
                with self._batch_sizes_lock:
                    self.split_batches += 1
                return [outcome for step in steps for outcome in self._answer([step])]
            log.exception("session %s: the model failed on its frame", steps[0].session.id)
            return [error]
        with self._batch_sizes_lock:
            self._batch_sizes[len(steps)] += 1
        for step, action in zip(steps, actions):
            session = step.session
            session.frame_size = step.size
            if action == STOP:
                session.stopped_at = session.steps
        return actions

    def batch_sizes(self) -> dict[int, int]:
        """Model calls so far by the number of frames each answered."""
        with self._batch_sizes_lock:
            return dict(sorted(self._batch_sizes.items()))


class StepBatcher:
    """Frames waiting for the model, answered in batches of up to ``max_batch`` by one task on the
    event loop (:meth:`run`), which hands each batch to the model thread. :meth:`submit` gives
    the future of a step's action (or of its refusal)."""

    def __init__(self, server: RobotServer):
        self.server = server
        self.waiting: deque[tuple[FrameStep, asyncio.Future]] = deque()
        self.arrived = asyncio.Event()

    def submit(self, step: FrameStep) -> asyncio.Future:
        future = asyncio.get_running_loop().create_future()
        self.waiting.append((step, future))
        self.arrived.set()
        return future

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        batch: list[tuple[FrameStep, asyncio.Future]] = []
        try:
            while True:
                while not self.waiting:
                    self.arrived.clear()
                    await self.arrived.wait()
                await self._gather()
                count = min(len(self.waiting), self.server.max_batch)
                batch = [self.waiting.popleft() for _ in range(count)]
                try:
                    outcomes = await loop.run_in_executor(self.server.model_executor, self.server.act_many,
                                                          [step for step, _ in batch])
                except Exception as error:  # never the batcher's end: the others keep being answered
                    log.exception("a batch of %d frames failed", len(batch))
                    outcomes = [error] * len(batch)
                answered_at = time.monotonic()
                for (step, future), outcome in zip(batch, outcomes):
                    step.session.answered_at = answered_at
                    if future.done():
                        continue
                    if isinstance(outcome, BaseException):
                        future.set_exception(outcome)
                    else:
                        future.set_result(outcome)
                batch = []
        finally:  # shut down: the frames still waiting are dropped, unused
            for _, future in [*batch, *self.waiting]:
                future.cancel()
            self.waiting.clear()

    async def _gather(self) -> None:
        """Waits, at most the batch window, for the frames expected within it (:meth:`_expected_until`),
        until ``max_batch`` are waiting: a batch starts as soon as no other frame is expected (a
        lone robot waits for nothing), and a robot that is late, or sent no frame, holds it back
        at most the window."""
        deadline = time.monotonic() + self.server.batch_window
        while len(self.waiting) < self.server.max_batch:
            now = time.monotonic()
            until = self._expected_until(now, deadline)
            if until is None or until <= now:
                return
            self.arrived.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.arrived.wait(), max(0.0, until - now))

    def _expected_until(self, now: float, deadline: float) -> float | None:
        """Until when a frame not yet waiting is worth waiting for (None: none is): the next frame
        of each session not waiting whose :meth:`RobotSession.next_frame_at` lies between a
        window ago and ``deadline`` (a body arriving for at most a window; a robot answered with
        the others, due in milliseconds; for a session that ended with STOP, its robot's next
        episode's first frame), each waited for until a window after it was due. A session
        answered by the batch just run counts as answered, though its reply is still being sent."""
        window = self.server.batch_window
        waiting = {id(step.session) for step, _ in self.waiting}
        until = None
        for session in self.server.sessions.values():
            if id(session) in waiting:
                continue
            due = session.next_frame_at()
            if now - window <= due <= deadline:
                until = min(deadline, due + window) if until is None else min(until, due + window)
        return until


# ----------------------------------------------------------------------------- HTTP
SERVER_KEY = web.AppKey("fnav_server", RobotServer)
BATCHER_KEY = web.AppKey("fnav_batcher", StepBatcher)
MAX_FRAME_BYTES_KEY = web.AppKey("fnav_max_frame_bytes", int)
BODY_TIMEOUT_KEY = web.AppKey("fnav_body_timeout", float)


def _preview(text: str, limit: int = _LOGGED_INSTRUCTION_CHARS) -> str:
    return repr(text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)")


async def _read_body(request: web.Request, limit: int, what: str) -> bytes:
    """The body, refused past ``limit`` bytes (413) or after the app's body timeout (408)."""
    if request.content_length is not None and request.content_length > limit:
        raise FrameTooLarge(f"the {what} is {request.content_length} bytes, more than the limit of {limit}")
    timeout = request.app[BODY_TIMEOUT_KEY]
    try:
        body = await asyncio.wait_for(request.read(), timeout)
    except TimeoutError:
        raise RequestTimeout(f"the {what} did not arrive within {timeout:g} s") from None
    except web.HTTPRequestEntityTooLarge:  # a chunked body without Content-Length
        raise FrameTooLarge(f"the {what} is more than the limit of {limit} bytes") from None
    if len(body) > limit:
        raise FrameTooLarge(f"the {what} is {len(body)} bytes, more than the limit of {limit}")
    return body


def _bearer_auth(token: str):
    expected = f"Bearer {token}".encode()

    @web.middleware
    async def check(request: web.Request, handler):
        given = request.headers.get("Authorization", "").encode()
        if not secrets.compare_digest(given, expected):
            raise Unauthorized("this server needs Authorization: Bearer TOKEN (the token it was started with)"
                               if not given else "the Authorization: Bearer token is not this server's")
        return await handler(request)

    return check


def _error(status: int, message: str, headers=None) -> web.Response:
    return web.json_response({"error": message}, status=status, headers=headers)


@web.middleware
async def _json_errors(request: web.Request, handler):
    """Every refusal as JSON ``{"error": ...}``, aiohttp's own (404 route, 405, 413) included."""
    try:
        return await handler(request)
    except ServeError as error:
        headers = {"WWW-Authenticate": "Bearer"} if error.status == 401 else None
        return _error(error.status, str(error), headers=headers)
    except web.HTTPException as error:
        if error.status < 400:
            raise
        text = error.text or ""
        message = text if text and not text.startswith(f"{error.status}:") else f"{error.reason}"
        allow = {"Allow": error.headers["Allow"]} if "Allow" in error.headers else None
        return _error(error.status, f"{message} ({request.method} {request.path})", headers=allow)
    except Exception as error:  # answer, and keep serving the other robots
        log.exception("%s %s failed", request.method, request.path)
        return _error(500, f"internal error: {type(error).__name__}: {error}")


async def _create_session(request: web.Request) -> web.Response:
    import json

    server = request.app[SERVER_KEY]
    raw = await _read_body(request, MAX_JSON_BYTES, "JSON body")
    try:
        body = json.loads(raw)
    except ValueError as error:  # json.JSONDecodeError, or undecodable text
        raise BadRequest(f'the body must be JSON {{"instruction": "..."}}: {error}') from None
    except RecursionError:
        raise BadRequest("the JSON body is nested too deeply") from None
    if not isinstance(body, dict):
        raise BadRequest(f'the body must be a JSON object {{"instruction": "..."}}, got {type(body).__name__}')
    session = server.open_session(body.get("instruction"), body.get("episode_id"))
    log.info("session %s opened (%d open): %s", session.id, len(server.sessions), _preview(session.instruction))
    return web.json_response({"session": session.id, "step": 0, "episode_id": session.episode_id,
                              "max_steps": server.max_steps}, status=201)


async def _post_frame(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    max_bytes = request.app[MAX_FRAME_BYTES_KEY]
    session = server.session(request.match_info["session"])
    if session.stopped_at is not None:
        raise SessionConflict(f"session {session.id} already ended with STOP at step {session.stopped_at}; "
                              "DELETE it and POST /sessions for a new episode")
    if session.busy:
        raise SessionConflict(f"session {session.id} is still answering its previous frame; send one frame at a "
                              "time and wait for the action")
    if request.content_type not in FRAME_CONTENT_TYPES and request.body_exists:
        # aiohttp reports application/octet-stream when no type is sent.
        raise UnsupportedMediaType(f"a frame is JPEG or PNG bytes (Content-Type image/jpeg or image/png), "
                                   f"not {request.content_type}")
    if request.content_length is not None and request.content_length > max_bytes:
        raise FrameTooLarge(f"the frame is {request.content_length} bytes, more than the limit of {max_bytes}")
    session.busy = True  # before the first await: a second frame meanwhile is refused, not interleaved
    session.frame_begins(time.monotonic())
    answered: asyncio.Future | None = None

    def release(_=None) -> None:
        session.busy = False
        session.last_used = server.clock()

    try:
        body = await _read_body(request, max_bytes, "frame")
        started = time.perf_counter()  # the frame is here: checking, waiting for the model, the step
        step = FrameStep(session, encoded=body, queued_at=time.monotonic())  # its bytes checked, not decoded
        server.check_frame(session, step.size)  # before it waits for the model
        answered = request.app[BATCHER_KEY].submit(step)
        # Shielded: a request cancelled meanwhile leaves its session busy until the model is done with it.
        action = await asyncio.shield(answered)
        latency_ms = (time.perf_counter() - started) * 1000
    finally:
        if answered is None or answered.done():
            release()
        else:
            answered.add_done_callback(release)
    texts = session.texts
    return web.json_response({"action": action, "action_name": ACTION_NAMES[action], "step": session.steps,
                              "done": action == STOP, "latency_ms": round(latency_ms, 3),
                              "text": texts[-1] if texts else ""})


async def _delete_session(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    session = server.close_session(request.match_info["session"])
    log.info("session %s closed after %d steps (%d open)", session.id, session.steps, len(server.sessions))
    return web.json_response({"session": session.id, "steps": session.steps})


async def _health(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    return web.json_response({
        "model": server.model_dir, "device": str(server.device), "sessions": len(server.sessions),
        "max_sessions": server.max_sessions, "session_timeout_s": server.session_timeout,
        "max_steps": server.max_steps, "max_frame_bytes": request.app[MAX_FRAME_BYTES_KEY],
        "kept_bytes": sum(session.kept_bytes() for session in list(server.sessions.values())),
        "max_batch": server.max_batch, "batch_window_ms": server.batch_window * 1000,
        "batches": {str(size): calls for size, calls in server.batch_sizes().items()},
        "split_batches": server.split_batches, "memory": _memory(),
    })


def _memory() -> dict:
    """The process's resident and C-heap bytes (null where the system does not say)."""
    heap = heap_usage()
    return {"rss_bytes": resident_bytes(), "heap_in_use_bytes": None if heap is None else heap["in_use"],
            "heap_free_bytes": None if heap is None else heap["free"]}


def make_app(server: RobotServer, *, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
             cleanup_interval: float | None = None, token: str | None = None,
             body_timeout: float = DEFAULT_BODY_TIMEOUT) -> web.Application:
    """The aiohttp application serving ``server`` (routes in the module doc). ``cleanup_interval``:
    seconds between sweeps of idle sessions (default: a tenth of the timeout, at most 30 s).
    ``token``: the bearer token every request must carry (None: none asked). ``body_timeout``:
    seconds a request body may take to arrive. The caller owns ``server``:
    :meth:`RobotServer.close` it after the app is done."""
    if max_frame_bytes < 1:
        raise ValueError(f"max_frame_bytes must be >= 1, got {max_frame_bytes}")
    if not body_timeout > 0:
        raise ValueError(f"body_timeout must be > 0, got {body_timeout}")
    if token is not None and not token.strip():
        raise ValueError("the bearer token is empty")
    interval = min(server.session_timeout / 10, 30.0) if cleanup_interval is None else float(cleanup_interval)
    # JSON bodies are tiny; frames are the largest thing a client may send.
    middlewares = [_json_errors] + ([_bearer_auth(token)] if token is not None else [])
    app = web.Application(client_max_size=max(max_frame_bytes, MAX_JSON_BYTES), middlewares=middlewares)
    app[SERVER_KEY] = server
    app[MAX_FRAME_BYTES_KEY] = int(max_frame_bytes)
    app[BODY_TIMEOUT_KEY] = float(body_timeout)
    app[BATCHER_KEY] = batcher = StepBatcher(server)
    app.router.add_post("/sessions", _create_session)
    app.router.add_post("/sessions/{session}/frames", _post_frame)
    app.router.add_delete("/sessions/{session}", _delete_session)
    app.router.add_get("/health", _health)

    async def sweep_idle_sessions_and_batch_frames(app: web.Application):
        async def sweep():
            while True:
                await asyncio.sleep(interval)
                server.expire_idle()

        tasks = [asyncio.create_task(sweep()), asyncio.create_task(batcher.run())]
        yield
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    app.cleanup_ctx.append(sweep_idle_sessions_and_batch_frames)
    return app


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this machine only."""
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def serve(model_dir: str | Path, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, device="cpu", *,
          tokenizer: str | Path | None = None, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES,
          session_timeout: float = DEFAULT_SESSION_TIMEOUT, max_sessions: int = DEFAULT_MAX_SESSIONS,
          max_steps: int = MAX_STEPS, token: str | None = None, body_timeout: float = DEFAULT_BODY_TIMEOUT,
          queue_timeout: float = DEFAULT_QUEUE_TIMEOUT, max_batch: int = DEFAULT_MAX_BATCH,
          batch_window: float = DEFAULT_BATCH_WINDOW,
          report: Callable[[str], None] = print, **agent_options) -> None:
    """Loads ``model_dir`` onto ``device`` and serves it on ``host:port`` until interrupted.
    ``token``: the bearer token (required unless ``host`` is loopback)."""
    if token is None and not is_loopback(host):
        raise ValueError(f"{host} is reachable from other machines, and this server would answer anyone: give it "
                         f"a bearer token (--token TOKEN or {TOKEN_ENVIRONMENT}; clients send Authorization: "
                         "Bearer TOKEN)")
    if not logging.getLogger().handlers:  # sessions opened, closed and expired; not every frame
        logging.basicConfig(format="%(asctime)s %(levelname)s %(message)s")
        log.setLevel(logging.INFO)
    hold_mmap_threshold()  # before the model loads: a frame's large blocks are returned when freed
    started = time.perf_counter()
    server = RobotServer.from_model_dir(model_dir, device=device, tokenizer=tokenizer,
                                        session_timeout=session_timeout, queue_timeout=queue_timeout,
                                        max_sessions=max_sessions, max_steps=max_steps, max_batch=max_batch,
                                        batch_window=batch_window, **agent_options)
    parameters = sum(p.numel() for p in server.model.parameters())
    dtype = next(server.model.parameters()).dtype
    report(f"fnav-train serve: loaded {model_dir} ({parameters / 1e6:.1f}M parameters, {dtype}) on {server.device} "
           f"in {time.perf_counter() - started:.1f} s; up to {max_sessions} sessions, answered {max_batch} at a time "
           f"(a {batch_window * 1000:g} ms batch window), {session_timeout:g} s idle "
           f"timeout, STOP after {max_steps} steps, frames up to {max_frame_bytes} bytes, "
           f"{'a bearer token required' if token is not None else 'no token (loopback only)'}")
    report(f"endpoints: POST http://{host}:{port}/sessions, POST .../sessions/ID/frames, DELETE .../sessions/ID, "
           f"GET .../health")
    try:
        web.run_app(make_app(server, max_frame_bytes=max_frame_bytes, token=token, body_timeout=body_timeout),
                    host=host, port=port, print=report)
    finally:
        server.close()


__all__ = [
    "DEFAULT_BATCH_WINDOW",
    "DEFAULT_BODY_TIMEOUT",
    "DEFAULT_MAX_FRAME_BYTES",
    "DEFAULT_MAX_INSTRUCTION_BYTES",
    "DEFAULT_MAX_BATCH",
    "DEFAULT_MAX_INSTRUCTION_TOKENS",
    "DEFAULT_MAX_SESSIONS",
    "DEFAULT_PIXEL_THREADS",
    "DEFAULT_PORT",
    "DEFAULT_QUEUE_TIMEOUT",
    "DEFAULT_SESSION_TIMEOUT",
    "FrameStep",
    "ModelBusy",
    "RobotServer",
    "RobotSession",
    "ServeError",
    "StepBatcher",
    "TOKEN_ENVIRONMENT",
    "decode_frame",
    "frame_size",
    "is_loopback",
    "make_app",
    "serve",
]
