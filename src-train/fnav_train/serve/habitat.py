"""fnav's FutureNav as a Habitat VLN-CE agent, and the released evaluation loop around it.

Habitat's agent interface (``habitat.core.agent.Agent`` in habitat-lab 0.1.7) is ``reset()`` before
each episode and ``act(observations) -> {"action": id}``. In the release's task configs
(``eval/config/vlnce_task_futurenav*.yaml``) the observations are a dict with ``"rgb"`` (uint8
``[480, 640, 3]``, the RGB_SENSOR) and ``"instruction"`` (habitat's InstructionSensor: ``{"text",
"tokens", "trajectory_id"}``); the action ids are ``POSSIBLE_ACTIONS: [STOP, MOVE_FORWARD,
TURN_LEFT, TURN_RIGHT]``, fnav's ids. The released ``eval/run.py`` calls ``act(obs, info,
episode_id)``; both agents here take that call too.

Two agents, one interface:

* :class:`HabitatAgent`: a :class:`fnav_train.serve.agent.FutureNavAgent` in this process, from an
  fnav run directory or an ``fnav-train export`` (``HabitatAgent.load(path)``). For a Python that
  has both fnav (3.11+) and habitat.
* :class:`RemoteHabitatAgent`: sends each frame to ``fnav-train serve`` over HTTP and returns its
  action. For the release's own environment (habitat-sim 0.1.7 and habitat-lab 0.1.7 are built
  for Python 3.9, older than fnav's): this module imports only the standard library at import time
  and runs on Python 3.9 (``PYTHONPATH=path/to/fnav/src-train``).

Neither subclasses ``habitat.core.agent.Agent``: that class holds no code (both methods raise
``NotImplementedError``), and nothing in habitat-lab 0.1.7's ``Benchmark``, VLN-CE's
``evaluate_agent`` or the release's ``run.py`` checks the type; subclassing would mean importing
habitat (and habitat_sim) whenever the agent is, or a class whose bases depend on what is
installed. They are duck-typed, and the tests hold the interface.

:func:`evaluate_vlnce` is the release's evaluation loop (``eval/run.py``'s ``evaluate``) over any
habitat-like ``Env``, writing the release's result files; ``python -m fnav_train.serve.habitat``
builds that ``Env`` as ``run.py`` does (habitat, habitat_sim and VLN-CE's ``vlnce_baselines`` are
imported there only, with :class:`fnav_train.errors.HabitatUnavailableError` naming what is
missing). docs/habitat.md has the step-by-step.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time
import urllib.error
import urllib.request
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fnav_train.atomic import write_text
from fnav_train.errors import HabitatObservationError, HabitatUnavailableError, RemoteAgentError

#: STOP's id in the release's task configs (POSSIBLE_ACTIONS: [STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]),
#: fnav_train.actions.STOP; not imported from there, which needs the native extension (not on Python 3.9).
HABITAT_STOP = 0
#: The measures ``eval/run.py`` keeps per episode (``target_key``), when the task config has them.
RESULT_MEASURES = ("distance_to_goal", "success", "spl", "ndtw", "path_length", "oracle_success")
#: ``eval/run.py``'s defaults when the config's EVAL section does not set them.
DEFAULT_EARLY_STOP_ROTATION = 25
DEFAULT_MAX_STEPS = 400
#: Where ``fnav-train serve`` and this client read the bearer token (fnav_train.serve.server.TOKEN_ENVIRONMENT).
TOKEN_ENVIRONMENT = "FNAV_SERVE_TOKEN"
DEFAULT_SERVER = "http://127.0.0.1:8765"
SETUP_PAGE = "docs/habitat.md"
#: ``HabitatAgent.from_export``'s ``system_prompt`` when none is given: the export's, else the
#: released one (``None`` means no system turn, so it cannot mark "not given").
EXPORTS_SYSTEM_PROMPT = object()


# ----------------------------------------------------------------------------- observations
def read_observation(observations: Any) -> tuple[Any, str]:
    """``(rgb, instruction text)`` of a VLN-CE observation dict, checked: ``"rgb"`` an RGB frame,
    uint8 ``[H, W, 3]``, and ``"instruction"`` a dict whose ``"text"`` is a non-empty string.
    Raises :class:`HabitatObservationError` naming the field."""
    if not isinstance(observations, Mapping):
        raise HabitatObservationError(f"observations must be a dict (habitat's Observations), got "
                                      f"{type(observations).__name__}")
    if "rgb" not in observations:
        raise HabitatObservationError(f'observations has no "rgb" (keys: {sorted(map(str, observations))}): the '
                                      "task config needs SIMULATOR.AGENT_0.SENSORS: [RGB_SENSOR]")
    rgb = observations["rgb"]
    shape = tuple(getattr(rgb, "shape", ()))
    dtype = str(getattr(rgb, "dtype", type(rgb).__name__))
    if dtype != "uint8" or len(shape) != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
        raise HabitatObservationError(f'observations["rgb"] must be an RGB frame, uint8 [H, W, 3], got {dtype} '
                                      f"{list(shape)}")
    if "instruction" not in observations:
        raise HabitatObservationError(f'observations has no "instruction" (keys: {sorted(map(str, observations))}):'
                                      " the task config needs INSTRUCTION_SENSOR in TASK.SENSORS")
    instruction = observations["instruction"]
    if not isinstance(instruction, Mapping) or "text" not in instruction:
        raise HabitatObservationError('observations["instruction"] must be a dict with "text" (habitat\'s '
                                      f"InstructionSensor), got {_shown(instruction)}")
    text = instruction["text"]
    if not isinstance(text, str) or not text.strip():
        raise HabitatObservationError(f'observations["instruction"]["text"] must be a non-empty string, got '
                                      f"{_shown(text)}")
    return rgb, text


def _shown(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:80]}{'...' if len(text) > 80 else ''}"


def png_bytes(rgb: Any) -> bytes:
    """A lossless PNG of an RGB uint8 ``[H, W, 3]`` frame (standard library only: the release's
    environment need not have Pillow's newest)."""
    height, width, _ = (int(n) for n in rgb.shape)
    raw = rgb.tobytes()  # C order whatever the array's strides
    row = width * 3
    scanlines = b"".join(b"\x00" + raw[y * row:(y + 1) * row] for y in range(height))  # filter 0: none

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(scanlines, 1))
            + chunk(b"IEND", b""))


class _EpisodeInstruction:
    """The instruction an episode started with: Habitat's ``reset()`` carries none, so the
    episode starts at its first observation; a different one later means a missed ``reset()``."""

    def __init__(self) -> None:
        self.text: str | None = None

    def check(self, text: str) -> bool:
        """True at the episode's first observation."""
        if self.text is None:
            self.text = text
            return True
        if text != self.text:
            raise HabitatObservationError(
                f'observations["instruction"]["text"] changed within an episode (was {self.text[:60]!r}, now '
                f"{text[:60]!r}): call reset() before each episode")
        return False


# ----------------------------------------------------------------------------- agents
class HabitatAgent:
    """A Habitat VLN-CE agent over a ``FutureNavAgent`` in this process: ``reset()``, then
    ``act(observations) -> {"action": id}`` per step (``act(obs, info, episode_id)`` as the
    release's ``run.py`` calls it takes the same path; ``info`` is not read). The episode's
    instruction is read from its first observation; the frames go to the agent as they are."""

    def __init__(self, agent) -> None:
        self.agent = agent
        self._instruction = _EpisodeInstruction()

    @classmethod
    def load(cls, path: str | os.PathLike, **options) -> HabitatAgent:
        """From an fnav run directory (``config.yaml`` + ``checkpoints/``: :meth:`from_run`) or an
        ``fnav-train export`` directory (``config.json``: :meth:`from_export`)."""
        path = Path(path)
        if (path / "config.yaml").is_file() and (path / "checkpoints").is_dir():
            return cls.from_run(path, **options)
        if (path / "config.json").is_file():
            return cls.from_export(path, **options)
        raise FileNotFoundError(f"{path} is neither an fnav run directory (config.yaml and checkpoints/) nor an "
                                "export (config.json; fnav-train export RUN OUT)")

    @classmethod
    def from_run(cls, run_dir: str | os.PathLike, *, step: int | None = None, device=None,
                 max_steps: int | None = None) -> HabitatAgent:
        """The run's model at checkpoint ``step`` (default: the newest) with the run's own agent
        (``run_agent``: its tokenizer, prompt, pixel settings and history length)."""
        from fnav_train.run.model import load_run_model
        from fnav_train.serve.agent import run_agent

        model, run, _ = load_run_model(run_dir, step, report=None)
        agent = run_agent(model.to(_device(device)), run, max_steps=max_steps)
        return cls(agent)

    @classmethod
    def from_export(cls, model_dir: str | os.PathLike, *, device=None, tokenizer: str | os.PathLike | None = None,
                    system_prompt: str | None | object = EXPORTS_SYSTEM_PROMPT, user_template: str | None = None,
                    **agent_options) -> HabitatAgent:
        """An exported model with ``tokenizer`` (default: its ``tokenizer.json``) and the agent
        options the model trained with (``max_history``, ``min_pixels``, ``max_pixels``,
        ``vggt_width``, ``max_steps``; ``system_prompt=None`` for a run without a system turn,
        ``user_template`` the run's ``data.user_template``), as ``fnav-train serve`` takes them;
        the defaults are the released agent's, but the prompt's are the export's (the run's)."""
        from fnav_data.text import ChatTokenizer

        from fnav_train.model.export import exported_prompt, load_exported
        from fnav_train.serve.agent import FutureNavAgent

        model_dir = Path(model_dir)
        tokenizer = Path(tokenizer) if tokenizer is not None else model_dir / "tokenizer.json"
        if not tokenizer.is_file():
            raise FileNotFoundError(f"no tokenizer {tokenizer}: export with --assets-from DIR, or pass tokenizer=FILE")
        model, _ = load_exported(model_dir)
        model = model.to(_device(device))
        prompt = exported_prompt(model_dir)  # empty for a released checkpoint: ChatTokenizer's released defaults
        if system_prompt is not EXPORTS_SYSTEM_PROMPT:
            prompt["system_prompt"] = system_prompt
        if user_template is not None:
            prompt["user_template"] = user_template
        chat = ChatTokenizer(str(tokenizer), **prompt)
        return cls(FutureNavAgent(model, chat, **agent_options))

    def reset(self) -> None:
        """Before each episode: the next observation starts a new one (no frames, an empty
        spatial cache)."""
        self._instruction = _EpisodeInstruction()

    def act(self, observations, info=None, episode_id=None) -> dict[str, int]:
        rgb, text = read_observation(observations)
        import numpy as np

        if self._instruction.check(text):
            self.agent.reset(text, episode_id)
        return {"action": int(self.agent.act(np.asarray(rgb)))}

    @property
    def step(self) -> int:
        """Frames seen in this episode."""
        return self.agent.step


def _device(device):
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class RemoteHabitatAgent:
    """A Habitat VLN-CE agent whose policy is ``fnav-train serve`` at ``server``: one session per
    episode (opened at its first observation, closed by the next ``reset()`` or :meth:`close`),
    each frame posted as a lossless PNG, the server's action returned. Standard library only, for
    the release's Python 3.9 environment. ``token``: the server's bearer token (default
    ``$FNAV_SERVE_TOKEN``). A refused request raises :class:`RemoteAgentError` with the server's
    reason."""

    def __init__(self, server: str = DEFAULT_SERVER, *, token: str | None = None, timeout: float = 120.0) -> None:
        self.server = server.rstrip("/")
        self.token = token if token is not None else os.environ.get(TOKEN_ENVIRONMENT) or None
        self.timeout = float(timeout)
        self.session: str | None = None
        self.replies: list[dict] = []  # this episode's answers (action, text, latency_ms, ...)
        self._instruction = _EpisodeInstruction()

    def reset(self) -> None:
        self.close()
        self._instruction = _EpisodeInstruction()
        self.replies = []

    def act(self, observations, info=None, episode_id=None) -> dict[str, int]:
        rgb, text = read_observation(observations)
        if self._instruction.check(text):
            request = {"instruction": text}
            if episode_id is not None:
                request["episode_id"] = episode_id if isinstance(episode_id, (str, int)) else str(episode_id)
            self.session = self._call("POST", "/sessions", json.dumps(request).encode(), "application/json")["session"]
        reply = self._call("POST", f"/sessions/{self.session}/frames", png_bytes(rgb), "image/png")
        self.replies.append(reply)
        return {"action": int(reply["action"])}

    def close(self) -> None:
        """Ends the open session, if any (one the server already expired is gone anyway)."""
        session, self.session = self.session, None
        if session is not None:
            self._call("DELETE", f"/sessions/{session}", gone_is_fine=True)

    def __enter__(self) -> RemoteHabitatAgent:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method: str, path: str, body: bytes | None = None, kind: str | None = None, *,
              gone_is_fine: bool = False) -> dict:
        headers = {} if kind is None else {"Content-Type": kind}
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        request = urllib.request.Request(self.server + path, body, headers, method=method)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as reply:
                return json.load(reply)
        except urllib.error.HTTPError as error:
            if gone_is_fine and error.code == 404:
                return {}
            try:
                reason = json.load(error).get("error", "")
            except ValueError:
                reason = ""
            raise RemoteAgentError(f"{self.server}: {method} {path} answered {error.code}: {reason or error.reason}"
                                   ) from None
        except (urllib.error.URLError, OSError) as error:
            raise RemoteAgentError(f"cannot reach fnav-train serve at {self.server} ({method} {path}): "
                                   f"{getattr(error, 'reason', error)}; start it with `fnav-train serve MODEL_DIR`"
                                   ) from None


# ----------------------------------------------------------------------------- the released loop
def completed_episodes(result_path: str | os.PathLike) -> set[str]:
    """Episode ids with a ``log/stats_{id}.json`` (the release's resume rule)."""
    log = Path(result_path) / "log"
    if not log.is_dir():
        return set()
    return {name[len("stats_"):-len(".json")] for name in os.listdir(log)
            if name.startswith("stats_") and name.endswith(".json")}


def evaluate_vlnce(agent, env, result_path: str | os.PathLike, *, split_id: int = 0,
                   early_stop_rotation: int = DEFAULT_EARLY_STOP_ROTATION, early_stop_steps: int = DEFAULT_MAX_STEPS,
                   save_stats: bool = True, report=print) -> dict:
    """The release's evaluation loop (``eval/run.py``'s ``evaluate``) over ``env``, a habitat
    ``Env`` (``episodes``, ``reset() -> observations``, ``step({"action": id})``,
    ``episode_over``, ``get_metrics()``, ``current_episode``) or one that behaves like it.

    Per episode: ``env.reset()``; an episode with a stats file already is ended with STOP and
    skipped; else ``agent.reset()`` and, until the episode is over, ``agent.act(obs, info,
    episode_id)`` with ``info = env.get_metrics()``; the action becomes STOP once
    ``distance_to_goal`` has not changed for more than ``early_stop_rotation`` steps or after
    more than ``early_stop_steps`` steps. Writes ``RESULT/log/stats_{episode_id}.json`` (the
    measures of :data:`RESULT_MEASURES` the task has, ``id``, ``steps``, plus fnav's ``actions``,
    the ids sent to the environment) and ``RESULT/summary_split_{split_id}.json``; returns the
    summary."""
    result_path = Path(result_path)
    log = result_path / "log"
    done_before = completed_episodes(result_path)
    results, skipped, steps_total, acting_s = [], 0, 0, 0.0
    for _ in range(len(env.episodes)):
        observations = env.reset()
        episode_id = env.current_episode.episode_id
        if str(episode_id) in done_before:
            skipped += 1
            env.step({"action": HABITAT_STOP})
            continue
        agent.reset()
        steps, unchanged, last_distance, actions = 0, 0, None, []
        while not env.episode_over:
            info = env.get_metrics()
            distance = info["distance_to_goal"]
            unchanged = unchanged + 1 if distance == last_distance else 0
            last_distance = distance
            started = time.perf_counter()
            action = agent.act(observations, info, episode_id)
            acting_s += time.perf_counter() - started
            if unchanged > early_stop_rotation or steps > early_stop_steps:
                action = {"action": HABITAT_STOP}
            steps += 1
            actions.append(int(action["action"]))
            observations = env.step(action)
        metrics = env.get_metrics()
        result = {key: _plain(metrics[key]) for key in RESULT_MEASURES if key in metrics}
        result.update(id=episode_id, steps=steps, actions=actions)
        results.append(result)
        steps_total += steps
        if save_stats:
            write_text(log / f"stats_{episode_id}.json", json.dumps(result, indent=4))
    merged = [json.loads((log / name).read_text()) for name in sorted(os.listdir(log))
              if name.startswith("stats_") and name.endswith(".json")] if log.is_dir() else results
    summary: dict[str, Any] = {"split_id": split_id, "num_episodes": len(env.episodes), "skipped": skipped,
                               "new_episodes": len(results), "total_completed": len(merged), "results": merged}
    if results:
        for key, name in (("success", "avg_success"), ("spl", "avg_spl"), ("distance_to_goal", "avg_dtg"),
                          ("path_length", "avg_path_length"), ("oracle_success", "avg_oracle_success")):
            summary[name] = sum(float(r.get(key, 0)) for r in results) / len(results)
        report(f"[split {split_id}] {len(results)} episodes: SR={summary['avg_success']:.4f} "
               f"SPL={summary['avg_spl']:.4f} NE={summary['avg_dtg']:.2f} TL={summary['avg_path_length']:.2f} "
               f"OS={summary['avg_oracle_success']:.4f}; {acting_s / max(steps_total, 1) * 1000:.0f} ms per act")
    write_text(result_path / f"summary_split_{split_id}.json", json.dumps(summary, indent=2))
    return summary


def _plain(value: Any) -> Any:
    """A measure as JSON takes it (habitat's are numpy scalars at times)."""
    return value.item() if hasattr(value, "item") else value


# ----------------------------------------------------------------------------- habitat itself
def require_habitat():
    """``habitat`` (habitat-lab), after checking ``habitat_sim`` imports; else
    :class:`HabitatUnavailableError` saying which is missing and where the set-up is."""
    for package, what in (("habitat_sim", "habitat-sim 0.1.7"), ("habitat", "habitat-lab 0.1.7")):
        try:
            module = __import__(package)
        except ImportError as error:
            raise HabitatUnavailableError(
                f"{package} cannot be imported ({error}): the Habitat evaluation needs {what} in this Python "
                f"({sys.executable}); {SETUP_PAGE} sets it up as the FutureNav release does") from None
    return module


def make_vlnce_env(exp_config: str, split_num: int, split_id: int, *, max_episodes: int = 0, gpu_id: int = 0):
    """``(config, Env)`` of one split of the episodes, as ``eval/run.py`` makes them: VLN-CE's
    ``get_config(exp_config)`` with the simulator on GPU ``gpu_id``, the dataset sorted by
    episode id, ``max_episodes`` > 0 drawn at random with seed 42, split ``split_id`` of
    ``split_num``. Only runs with habitat and habitat_sim (and VLN-CE's ``vlnce_baselines`` and
    ``habitat_extensions`` on ``sys.path``)."""
    require_habitat()
    try:
        from vlnce_baselines.config.default import get_config  # VLN-CE's; it registers habitat_extensions
    except ImportError as error:
        raise HabitatUnavailableError(
            f"VLN-CE's vlnce_baselines cannot be imported ({error}): put the VLN-CE checkout (vlnce_baselines/ and "
            f"habitat_extensions/) on PYTHONPATH; see {SETUP_PAGE}") from None
    import numpy as np
    from habitat.datasets import make_dataset

    config = get_config(exp_config)
    config.defrost()
    config.TASK_CONFIG.SIMULATOR.HABITAT_SIM_V0.GPU_DEVICE_ID = gpu_id
    config.freeze()
    dataset = make_dataset(id_dataset=config.TASK_CONFIG.DATASET.TYPE, config=config.TASK_CONFIG.DATASET)
    dataset.episodes.sort(key=lambda episode: episode.episode_id)
    np.random.seed(42)
    if max_episodes > 0:
        chosen = sorted(np.random.choice(len(dataset.episodes), min(max_episodes, len(dataset.episodes)),
                                         replace=False))
        dataset.episodes = [dataset.episodes[i] for i in chosen]
    return config, dataset.get_splits(split_num)[split_id]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m fnav_train.serve.habitat",
        description="Evaluate fnav's FutureNav in Habitat on VLN-CE (R2R-CE, RxR-CE) with the FutureNav "
                    "release's loop and result files (eval/run.py's). The policy is fnav-train serve at --server "
                    "(any Python, the release's 3.9 included), or a run or export loaded here with --model-path "
                    f"(a Python with fnav and habitat). Needs habitat-sim, habitat-lab and VLN-CE: {SETUP_PAGE}.")
    parser.add_argument("--exp-config", required=True, help="VLN-CE experiment config (eval/config/futurenav_r2r.yaml)")
    parser.add_argument("--split-num", type=int, default=1, help="parallel splits of the episodes (default 1)")
    parser.add_argument("--split-id", type=int, default=0, help="this process's split (default 0)")
    parser.add_argument("--result-path", required=True, help="where log/stats_*.json and summary_split_*.json go")
    policy = parser.add_mutually_exclusive_group(required=True)
    policy.add_argument("--server", help=f"fnav-train serve's address, e.g. {DEFAULT_SERVER} (token: "
                                         f"${TOKEN_ENVIRONMENT})")
    policy.add_argument("--model-path", help="an fnav run directory or an fnav-train export, loaded in this process")
    parser.add_argument("--max-steps", type=int, default=DEFAULT_MAX_STEPS,
                        help="STOP after this many steps, as run.py's --max-steps (default: the config's "
                             f"EVAL.EARLY_STOP_STEPS, else {DEFAULT_MAX_STEPS})")
    parser.add_argument("--max-episodes", type=int, default=0, help="episodes drawn at random, seed 42 (0: all)")
    parser.add_argument("--gpu-id", type=int, default=0, help="the GPU habitat-sim renders on (and --model-path runs)")
    parser.add_argument("--no-stats", action="store_true", help="write no log/stats_*.json (run.py's --exp-save)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config, dataset = make_vlnce_env(args.exp_config, args.split_num, args.split_id,
                                         max_episodes=args.max_episodes, gpu_id=args.gpu_id)
        remaining = {str(episode.episode_id) for episode in dataset.episodes} - completed_episodes(args.result_path)
        if not remaining:
            print(f"[split {args.split_id}] all {len(dataset.episodes)} episodes are done already")
            return 0
        if args.server is not None:
            agent = RemoteHabitatAgent(args.server)
        else:
            try:
                agent = HabitatAgent.load(args.model_path, device=f"cuda:{args.gpu_id}")
            except ImportError as error:  # the release's Python 3.9 has no torch of fnav's
                raise HabitatUnavailableError(
                    f"--model-path loads fnav's model in this Python ({sys.executable}), which cannot import it "
                    f"({error}): run fnav-train serve in fnav's environment and pass --server; see {SETUP_PAGE}"
                ) from None
        from habitat import Env

        env = Env(config.TASK_CONFIG, dataset)
        try:
            evaluate_vlnce(agent, env, args.result_path, split_id=args.split_id,
                           early_stop_rotation=config.EVAL.get("EARLY_STOP_ROTATION", DEFAULT_EARLY_STOP_ROTATION),
                           early_stop_steps=config.EVAL.get("EARLY_STOP_STEPS", args.max_steps),
                           save_stats=not args.no_stats)
        finally:
            env.close()
            if isinstance(agent, RemoteHabitatAgent):
                agent.close()
    except (HabitatUnavailableError, RemoteAgentError, HabitatObservationError, FileNotFoundError) as error:
        print(f"fnav_train.serve.habitat: error: {error}", file=sys.stderr)
        return 1
    return 0


__all__ = ["DEFAULT_SERVER", "HABITAT_STOP", "HabitatAgent", "RESULT_MEASURES", "RemoteHabitatAgent",
           "build_parser", "completed_episodes", "evaluate_vlnce", "main", "make_vlnce_env", "png_bytes",
           "read_observation", "require_habitat"]

if __name__ == "__main__":
    sys.exit(main())
