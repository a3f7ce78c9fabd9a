"""The robot server under a fleet: load (1 to 64 robots, batched against one at a time) and a soak.

Starts ``fnav-train serve`` as its own process on 127.0.0.1 (a tiny random-weight model exported
to a temporary directory, or ``--model DIR``, an export) and drives it with robots over loopback
HTTP from this process: each robot opens a session, posts one camera frame (a ``--width`` x
``--height`` JPEG) at a time and waits for the action; at STOP it opens a new session.

``load``: for each robot count (``--robots``, default 1,4,16,64), each robot's episode of
``--frames`` frames against a server answering one frame at a time (``--max-batch 1
--batch-window 0``, as the server was) and against the batched server at each ``--windows``
batch window, interleaved, ``--rounds`` times. Per setting: steps/s (median of the rounds), the
p50/p90/p99 of a step's wait (client: frame posted to action back, all rounds), the mean batch
size (from ``GET /health``), the speed-up over one at a time and the p99 over the single-robot
step (the median wait of one robot served one frame at a time).

``soak``: ``--soak-robots`` robots for ``--soak-seconds`` with sessions opening and closing
(episodes of 5 to 30 frames), and hostile clients interleaved (damaged frames and bad session
bodies from the fuzz suite, bodies trickled slower than the body timeout, frames over the size
limit). The server's RSS (all of it, and its anonymous part) and its C heap in use (``GET /health``)
are sampled every ``--rss-every`` seconds: the table gives their slopes after ``--warm-up``
seconds. Every robot episode's answers (actions and raw texts) are checked against the same episode run by a
``FutureNavAgent`` alone in this process: the hostile clients and the batching must change none.
Any 5xx fails the run.

    /root/.cache/fnav/venv/bin/python bench/bench_serve.py load [--robots 1,4,16,64] [--rounds 3]
    /root/.cache/fnav/venv/bin/python bench/bench_serve.py soak [--soak-seconds 600]
    /root/.cache/fnav/venv/bin/python bench/bench_serve.py all      # both (the default)

The tiny export's prompt images are the tiny runs' (4096 pixels, VGGT width 56) unless
``--min-pixels``/``--max-pixels``/``--vggt-width`` say otherwise; ``--model``'s are the released
agent's unless told. Client and server share the machine's cores.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from aiohttp import ClientError, ClientSession, ClientTimeout
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # serve_fuzz: the fuzz suite's bodies
from serve_fuzz import BAD_SESSION_BODIES, damaged_frame  # noqa: E402

from fnav_train.actions import STOP  # noqa: E402

TINY_PIXELS = dict(min_pixels=4096, max_pixels=4096, vggt_width=56)
#: Robots' episodes in the soak: this many distinct (instruction, frames) scripts, 5 to 30 frames.
SOAK_SCRIPTS = 24
#: The soak server's frame limit, and the oversize frames the hostile clients send.
SOAK_MAX_FRAME_BYTES = 1 << 20
SOAK_BODY_TIMEOUT_S = 2.0


def tiny_export(directory: Path) -> Path:
    """A tiny random FutureNav (the tests' size) exported with the tiny tokenizer."""
    from fnav_train import FutureNavModel
    from fnav_train.model.export import export_released
    from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config
    from fnav_train.model.word_tokenizer import build_word_tokenizer

    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(tiny_qwen3vl_config(vision_depth=1, patch_size=16),
                                            tiny_futurenav_config())
    out = directory / "tiny-model"
    export_released(model, out)
    build_word_tokenizer().save(str(out / "tokenizer.json"))
    return out


def camera_frames(count: int, width: int, height: int, seed: int) -> list[bytes]:
    """Camera-like JPEGs (a gradient, shapes and noise), quality 90: ~108 KB at 640x480 (measured;
    the per-pixel noise is what costs the bytes)."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(count):
        ramp = np.linspace(30, 220, width)[None, :, None] * rng.uniform(0.3, 1.0, (1, 1, 3))
        rgb = np.broadcast_to(ramp, (height, width, 3)).copy()
        box = max(2, min(width, height) // 6)
        for _ in range(6):
            x, y = rng.integers(0, width - box), rng.integers(0, height - box)
            rgb[y:y + rng.integers(1, box), x:x + rng.integers(1, box)] = rng.uniform(0, 255, 3)
        rgb = np.clip(rgb + rng.normal(0, 12, rgb.shape), 0, 255).astype(np.uint8)
        data = io.BytesIO()
        Image.fromarray(rgb).save(data, "JPEG", quality=90)
        frames.append(data.getvalue())
    return frames


# ----------------------------------------------------------------------------- the server process
@dataclass
class ServerProcess:
    """``fnav-train serve`` on a free loopback port."""

    process: subprocess.Popen
    url: str
    log: Path

    @classmethod
    def start(cls, model_dir: Path, flags: list[str], log: Path) -> ServerProcess:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        command = [sys.executable, "-m", "fnav_train.cli", "serve", str(model_dir), "--port", str(port), *flags]
        with open(log, "wb") as out:
            process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        server = cls(process, f"http://127.0.0.1:{port}", log)
        deadline = time.monotonic() + 180
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"the server exited ({process.returncode}): {log.read_text()[-2000:]}")
            with contextlib.suppress(OSError):
                server.health()
                return server
            if time.monotonic() > deadline:
                server.stop()
                raise RuntimeError(f"the server did not answer /health in 180 s: {log.read_text()[-2000:]}")
            time.sleep(0.2)

    def health(self) -> dict:
        with urllib.request.urlopen(f"{self.url}/health", timeout=10) as reply:
            return json.loads(reply.read())

    def rss_bytes(self) -> tuple[int, int]:
        """(resident bytes, of which anonymous): the rest is file-backed, mostly shared libraries'
        code paged in as new code paths first run (libtorch alone maps ~0.5 GB), which no leak makes."""
        fields = {}
        for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines():
            name, _, value = line.partition(":")
            if name in ("VmRSS", "RssAnon"):
                fields[name] = int(value.split()[0]) * 1024
        if len(fields) != 2:
            raise RuntimeError(f"no VmRSS or RssAnon in /proc/{self.process.pid}/status")
        return fields["VmRSS"], fields["RssAnon"]

    def anonymous_by_mapping(self) -> dict[str, int]:
        """The resident anonymous bytes by mapping (``/proc/PID/smaps``): the main heap (``brk``),
        and the other anonymous mappings by size (CPython's object arenas are 1 MiB; glibc's thread
        arenas and thread stacks are larger)."""
        kinds: dict[str, int] = {}
        kind = None
        for line in Path(f"/proc/{self.process.pid}/smaps").read_text().splitlines():
            fields = line.split()
            if not fields[0].endswith(":"):  # a mapping's header: start-end perms offset device inode [path]
                start, end = (int(address, 16) for address in fields[0].split("-"))
                size, path = end - start, fields[5] if len(fields) > 5 else ""
                kind = ("main heap" if path == "[heap]" else None if path else
                        "mappings of 1 MiB or less" if size <= 2**20 else
                        "mappings of 1-8 MiB" if size < 8 * 2**20 else "mappings of 8 MiB or more")
            elif fields[0] == "Anonymous:" and kind is not None:
                kinds[kind] = kinds.get(kind, 0) + int(fields[1]) * 1024
        return kinds

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def model_calls(health: dict) -> tuple[int, int]:
    """(model calls, frames answered) so far."""
    sizes = {int(size): calls for size, calls in health["batches"].items()}
    return sum(sizes.values()), sum(size * calls for size, calls in sizes.items())


# ----------------------------------------------------------------------------- robots
class ServerError(RuntimeError):
    """The server answered 5xx, or a robot's frame was refused."""


async def run_episode(client: ClientSession, instruction: str, frames: list[bytes]) -> tuple[list[dict], list[float]]:
    """One robot's episode: a session, its frames until STOP or the last; (replies, waits)."""
    async with client.post("/sessions", json={"instruction": instruction}) as reply:
        body = await reply.json()
        if reply.status != 201:
            raise ServerError(f"POST /sessions: {reply.status} {body}")
    session, replies, waits = body["session"], [], []
    try:
        for frame in frames:
            started = time.perf_counter()
            async with client.post(f"/sessions/{session}/frames", data=frame,
                                   headers={"Content-Type": "image/jpeg"}) as reply:
                answer = await reply.json()
            waits.append(time.perf_counter() - started)
            if reply.status != 200:
                raise ServerError(f"a robot's frame was refused: {reply.status} {answer}")
            replies.append(answer)
            if answer["done"]:
                break
    finally:
        async with client.delete(f"/sessions/{session}") as reply:
            if reply.status >= 500:
                raise ServerError(f"DELETE: {reply.status} {await reply.text()}")
    return replies, waits


async def drive_fleet(url: str, robots: int, frames: list[bytes]) -> tuple[list[float], float]:
    """``robots`` robots, each posting ``frames`` (a new session after STOP, so every frame is a
    step); (every step's wait, wall seconds)."""

    async def robot(k: int) -> list[float]:
        waits, left = [], list(frames)
        while left:
            replies, episode_waits = await run_episode(client, f"walk to door number {k}", left)
            waits += episode_waits
            left = left[len(replies):]
        return waits

    async with ClientSession(url, timeout=ClientTimeout(total=600)) as client:
        started = time.perf_counter()
        waits = await asyncio.gather(*(robot(k) for k in range(robots)))
        return [w for robot_waits in waits for w in robot_waits], time.perf_counter() - started


# ----------------------------------------------------------------------------- load
@dataclass
class Setting:
    name: str
    flags: list[str]
    server: ServerProcess | None = None
    results: dict[int, list[tuple[list[float], float, float]]] = field(default_factory=dict)  # robots -> runs


def load(model_dir: Path, common: list[str], args, scratch: Path) -> None:
    frames = camera_frames(args.frames, args.width, args.height, seed=0)
    settings = [Setting("one at a time", ["--max-batch", "1", "--batch-window", "0"])]
    settings += [Setting(f"batched, window {window * 1000:g} ms",
                         ["--max-batch", str(args.max_batch), "--batch-window", str(window)])
                 for window in args.windows]
    robot_counts = args.robots
    sessions = str(max(robot_counts) + 8)
    try:
        for k, setting in enumerate(settings):
            setting.server = ServerProcess.start(model_dir, [*common, "--max-sessions", sessions, *setting.flags],
                                                 scratch / f"server-{k}.log")
            asyncio.run(drive_fleet(setting.server.url, 1, frames[:3]))  # warm-up, untimed
        for round_ in range(args.rounds):
            for robots in robot_counts:
                order = settings if round_ % 2 == 0 else settings[::-1]
                for setting in order:
                    calls_before = model_calls(setting.server.health())
                    waits, wall = asyncio.run(drive_fleet(setting.server.url, robots, frames))
                    calls_after = model_calls(setting.server.health())
                    calls = calls_after[0] - calls_before[0]
                    mean_batch = (calls_after[1] - calls_before[1]) / max(1, calls)
                    setting.results.setdefault(robots, []).append((waits, wall, mean_batch))
                    print(f"round {round_ + 1}/{args.rounds}: {robots:>3} robots, {setting.name:<24} "
                          f"{len(waits) / wall:7.1f} steps/s, mean batch {mean_batch:.1f}", file=sys.stderr)
    finally:
        for setting in settings:
            if setting.server is not None:
                setting.server.stop()
    one = settings[0]
    single_step = statistics.median(w for waits, _, _ in one.results[min(robot_counts)] for w in waits)
    print(f"\nsingle-robot step (1 robot, one at a time, median): {single_step * 1000:.1f} ms" if
          min(robot_counts) == 1 else "")
    print("| robots | server | steps/s (median of rounds) | vs one at a time | wait p50 (ms) | p90 | p99 | "
          "p99 / single step | mean batch |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for robots in robot_counts:
        baseline = statistics.median(len(waits) / wall for waits, wall, _ in one.results[robots])
        for setting in settings:
            runs = setting.results[robots]
            rate = statistics.median(len(waits) / wall for waits, wall, _ in runs)
            waits = np.array([w for run_waits, _, _ in runs for w in run_waits]) * 1000
            p50, p90, p99 = np.percentile(waits, [50, 90, 99])
            batch = statistics.mean(mean for _, _, mean in runs)
            print(f"| {robots} | {setting.name} | {rate:.1f} | {rate / baseline:.2f}x | {p50:.1f} | {p90:.1f} | "
                  f"{p99:.1f} | {p99 / (single_step * 1000):.2f} | {batch:.1f} |")


# ----------------------------------------------------------------------------- soak
@dataclass
class Script:
    instruction: str
    frames: list[bytes]
    reference: list[tuple[int, str]] | None = None  # (action, text) per frame, served alone


def soak_scripts(width: int, height: int) -> list[Script]:
    rng = random.Random(7)
    places = ["the kitchen", "the sofa", "the second door", "the stairs", "the window", "the red chair"]
    return [Script(f"walk past {rng.choice(places)} and stop near {rng.choice(places)} ({k})",
                   camera_frames(rng.randint(5, 30), width, height, seed=100 + k)) for k in range(SOAK_SCRIPTS)]


def reference_answers(model_dir: Path, scripts: list[Script], options: dict) -> None:
    """Each script's answers from a ``FutureNavAgent`` alone, in this process (the server's agent settings)."""
    from fnav_data.pixels import decode_rgb

    from fnav_train.model.export import load_exported
    from fnav_train.serve.agent import FutureNavAgent

    model, _ = load_exported(model_dir)
    agent = FutureNavAgent(model.eval(), str(model_dir / "tokenizer.json"), max_steps=10**6,
                           max_encoded_frames=9, **options)
    for script in scripts:
        agent.reset(script.instruction)
        script.reference = []
        for frame in script.frames:
            action = agent.act(decode_rgb(frame), encoded=frame)
            script.reference.append((action, agent.texts[-1]))
            if action == STOP:
                break


@dataclass
class SoakCounts:
    episodes: int = 0
    steps: int = 0
    mismatched: list[str] = field(default_factory=list)
    statuses: dict[str, int] = field(default_factory=dict)  # "hostile kind: status" -> count
    server_errors: list[str] = field(default_factory=list)

    def saw(self, kind: str, status: int, text: str = "") -> None:
        key = f"{kind}: {status}"
        self.statuses[key] = self.statuses.get(key, 0) + 1
        if status >= 500:
            self.server_errors.append(f"{key} {text[:200]}")


async def soak_robot(client: ClientSession, scripts: list[Script], rng: random.Random, deadline: float,
                     counts: SoakCounts, waits: list[float]) -> None:
    while time.monotonic() < deadline:
        script = rng.choice(scripts)
        try:
            replies, episode_waits = await run_episode(client, script.instruction, script.frames)
        except ServerError as error:
            counts.server_errors.append(str(error))
            continue
        waits += episode_waits
        counts.episodes += 1
        counts.steps += len(replies)
        answers = [(reply["action"], reply["text"]) for reply in replies]
        if answers != script.reference[: len(answers)] or len(answers) != len(script.reference):
            counts.mismatched.append(script.instruction)


#: What a hostile client sends, one request at a time.
HOSTILE_KINDS = ("damaged frame", "bad session body", "oversize frame", "slow body")


async def hostile_client(client: ClientSession, good: bytes, rng: random.Random, deadline: float,
                         counts: SoakCounts, kinds: tuple[str, ...] = HOSTILE_KINDS) -> None:
    """One hostile request at a time, of a random kind among ``kinds``, until the deadline."""
    while time.monotonic() < deadline:
        kind = rng.choice(kinds)
        if kind == "bad session body":
            async with client.post("/sessions", json=rng.choice(BAD_SESSION_BODIES)) as reply:
                counts.saw(kind, reply.status, await reply.text())
            continue
        async with client.post("/sessions", json={"instruction": "a hostile robot"}) as reply:
            session = (await reply.json())["session"]
        path = f"/sessions/{session}/frames"
        if kind == "damaged frame":
            for _ in range(5):
                async with client.post(path, data=damaged_frame(rng, good),
                                       headers={"Content-Type": "image/jpeg"}) as reply:
                    counts.saw(kind, reply.status, await reply.text())
        elif kind == "oversize frame":
            async with client.post(path, data=good + bytes(SOAK_MAX_FRAME_BYTES),
                                   headers={"Content-Type": "image/jpeg"}) as reply:
                counts.saw(kind, reply.status, await reply.text())
        else:  # the headers and a little of the body, then nothing until the server's body timeout

            async def trickle():
                yield good[:100]
                await asyncio.sleep(SOAK_BODY_TIMEOUT_S * 2)
                yield good[100:]

            with contextlib.suppress(OSError, ClientError, asyncio.TimeoutError):
                async with client.post(path, data=trickle(), headers={"Content-Type": "image/jpeg"}) as reply:
                    counts.saw(kind, reply.status, await reply.text())
        async with client.delete(f"/sessions/{session}") as reply:
            counts.saw(f"{kind} (DELETE)", reply.status, await reply.text())
        await asyncio.sleep(rng.uniform(0.05, 0.5))


def soak(model_dir: Path, common: list[str], options: dict, args, scratch: Path) -> None:
    scripts = soak_scripts(args.width, args.height)
    started = time.perf_counter()
    reference_answers(model_dir, scripts, options)
    print(f"soak: {len(scripts)} episode scripts answered alone in {time.perf_counter() - started:.1f} s",
          file=sys.stderr)
    server = ServerProcess.start(model_dir, [*common, "--max-sessions", str(args.soak_robots + 16),
                                             "--max-frame-bytes", str(SOAK_MAX_FRAME_BYTES),
                                             "--body-timeout", str(SOAK_BODY_TIMEOUT_S),
                                             "--max-encoded-frames", "9"], scratch / "soak-server.log")
    counts, waits, rss, mappings = SoakCounts(), [], [], {}

    async def main():
        deadline = time.monotonic() + args.soak_seconds
        rng = random.Random(11)

        async def sample_rss(client: ClientSession):
            begin = time.monotonic()
            while time.monotonic() < deadline:
                async with client.get("/health") as reply:
                    memory = (await reply.json())["memory"]
                heap = [memory[key] if memory[key] is not None else float("nan")
                        for key in ("heap_in_use_bytes", "heap_free_bytes")]
                rss.append((time.monotonic() - begin, *server.rss_bytes(), *heap))
                if "after warm-up" not in mappings and rss[-1][0] >= args.warm_up:
                    mappings["after warm-up"] = server.anonymous_by_mapping()
                await asyncio.sleep(args.rss_every)

        async with ClientSession(server.url, timeout=ClientTimeout(total=120)) as client:
            tasks = [soak_robot(client, scripts, random.Random(rng.random()), deadline, counts, waits)
                     for _ in range(args.soak_robots)]
            tasks += [hostile_client(client, scripts[0].frames[0], random.Random(rng.random()), deadline, counts,
                                     args.hostile_kinds) for _ in range(args.hostile_clients)]
            await asyncio.gather(sample_rss(client), *tasks)

    try:
        asyncio.run(main())
        health = server.health()
        mappings["at the end"] = server.anonymous_by_mapping()
    finally:
        server.stop()
    after = [sample for sample in rss if sample[0] >= args.warm_up]
    calls, answered = model_calls(health)
    print(f"\nsoak: {args.soak_robots} robots + {args.hostile_clients} hostile clients for {args.soak_seconds:g} s")
    print("| episodes | steps | steps/s | wait p50 / p99 / max (ms) | mean batch | split batches | answers unlike "
          f"alone | 5xx | RSS after {args.warm_up:g} s: first / last / max (MiB) | RSS slope (MiB/min) | "
          "anonymous: first / last / max (MiB) | anonymous slope (MiB/min) | heap in use: first / last / max (MiB) "
          "| heap in use slope (MiB/min) | heap free: first / last / max (MiB) | heap free slope (MiB/min) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    p50, p99, longest = np.percentile(np.array(waits) * 1000, [50, 99, 100]) if waits else (float("nan"),) * 3
    print(f"| {counts.episodes} | {counts.steps} | {counts.steps / args.soak_seconds:.1f} | {p50:.1f} / {p99:.1f} / "
          f"{longest:.1f} | {answered / max(1, calls):.1f} | {health['split_batches']} | {len(counts.mismatched)} | "
          f"{len(counts.server_errors)} | {memory_columns(after, 1)} | {memory_columns(after, 2)} | "
          f"{memory_columns(after, 3)} | {memory_columns(after, 4)} |")
    minutes = {}
    for t, *sizes in rss:
        minutes.setdefault(int(t // 60), sizes)
    print("at each minute, RSS / anonymous / heap in use / heap free (MiB): " + ", ".join(
        f"{m}: " + " / ".join(f"{size / 2**20:.0f}" for size in sizes) for m, sizes in sorted(minutes.items())))
    if len(mappings) == 2:
        first, last = mappings["after warm-up"], mappings["at the end"]
        print("anonymous resident MiB by mapping, after warm-up -> at the end: " + ", ".join(
            f"{kind} {first.get(kind, 0) / 2**20:.1f} -> {last.get(kind, 0) / 2**20:.1f}"
            for kind in sorted(set(first) | set(last))))
    print("hostile requests by kind and status: " + ", ".join(f"{k} x{n}" for k, n in sorted(counts.statuses.items())))
    for problem in (counts.server_errors + [f"answers unlike alone: {m}" for m in counts.mismatched])[:10]:
        print(f"  PROBLEM {problem}")
    if counts.server_errors or counts.mismatched:
        raise SystemExit(1)


def memory_columns(samples: list[tuple[float, int, int, float, float]], column: int) -> str:
    """"first / last / max | slope" (MiB, MiB per minute) of one column of the RSS samples."""
    if len(samples) < 3:
        return "n/a | n/a"
    minutes = [sample[0] / 60 for sample in samples]
    sizes = [sample[column] / 2**20 for sample in samples]
    slope = np.polyfit(minutes, sizes, 1)[0]
    return f"{sizes[0]:.0f} / {sizes[-1]:.0f} / {max(sizes):.0f} | {slope:+.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", nargs="?", choices=("load", "soak", "all"), default="all")
    parser.add_argument("--model", type=Path, help="an exported model directory (default: a tiny random one)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--min-pixels", type=int)
    parser.add_argument("--max-pixels", type=int)
    parser.add_argument("--vggt-width", type=int)
    parser.add_argument("--robots", type=lambda text: [int(n) for n in text.split(",")], default=[1, 4, 16, 64],
                        help="load: robot counts (default 1,4,16,64)")
    parser.add_argument("--frames", type=int, default=12, help="load: frames per robot (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=3, help="load: rounds (default %(default)s)")
    parser.add_argument("--max-batch", type=int, default=16, help="load: the batched servers' (default %(default)s)")
    parser.add_argument("--windows", type=lambda text: [float(n) for n in text.split(",")], default=[0.01],
                        help="load: batch windows in seconds, one batched server each (default 0.01, the server's)")
    parser.add_argument("--soak-seconds", type=float, default=600)
    parser.add_argument("--soak-robots", type=int, default=16)
    parser.add_argument("--hostile-clients", type=int, default=2)
    parser.add_argument("--hostile-kinds", type=lambda text: tuple(kind.strip() for kind in text.split(",")),
                        default=HOSTILE_KINDS, help="soak: what the hostile clients send, comma-separated (default: "
                        + ", ".join(HOSTILE_KINDS) + ")")
    parser.add_argument("--rss-every", type=float, default=5.0)
    parser.add_argument("--warm-up", type=float, default=120.0, help="soak: seconds before the RSS slope counts")
    args = parser.parse_args()
    options = {k: v for k, v in dict(min_pixels=args.min_pixels, max_pixels=args.max_pixels,
                                     vggt_width=args.vggt_width).items() if v is not None}
    if args.model is None:
        options = {**TINY_PIXELS, **options}
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        model_dir = args.model if args.model is not None else tiny_export(scratch)
        common = ["--device", args.device, "--max-steps", "1000000"]
        common += [flag for name, value in options.items() for flag in (f"--{name.replace('_', '-')}", str(value))]
        print(f"model: {args.model or 'tiny random export'} on {args.device}; {args.width}x{args.height} JPEG "
              f"frames; prompt images {options or 'as released'}; {os.cpu_count()} cores, torch threads "
              f"{torch.get_num_threads()} (client)")
        if args.what in ("load", "all"):
            load(model_dir, common, args, scratch)
        if args.what in ("soak", "all"):
            soak(model_dir, common, options, args, scratch)


if __name__ == "__main__":
    main()
