"""Per-step latency of the robot inference server (`fnav-train serve`), as a robot sees it.

Starts the server in this process on 127.0.0.1 (a tiny random-weight model exported to a temporary
directory, or ``--model DIR``, an export), then each of ``--robots`` clients opens a session and
posts ``--frames`` 640x480 JPEG frames one at a time over loopback HTTP, waiting for each action;
``--rounds`` times, alternating with the baseline below.
Prints, per step, the median and p90 of the time the client waited (HTTP, decoding, the model)
beside the server's own ``latency_ms`` (from the whole frame received to the action), their
difference (HTTP and JSON on loopback), and the baseline: the same frames decoded and given to a
``FutureNavAgent`` directly, in this process, without the server. A warm-up episode of 2 frames
runs first, untimed.

    /root/.cache/fnav/venv/bin/python bench/bench_serve.py [--frames 20] [--robots 1] [--model DIR]

The prompt images are the released agent's sizes unless ``--min-pixels``/``--max-pixels``/
``--vggt-width`` say otherwise. Client and server share this process (and its cores).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from aiohttp import ClientSession, web
from PIL import Image

from fnav_train.serve.server import RobotServer, make_app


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
    """Camera-like JPEGs (a gradient, shapes and noise), quality 90: ~40-60 KB at 640x480."""
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(count):
        ramp = np.linspace(30, 220, width)[None, :, None] * rng.uniform(0.3, 1.0, (1, 1, 3))
        rgb = np.broadcast_to(ramp, (height, width, 3)).copy()
        for _ in range(6):
            x, y = rng.integers(0, width - 80), rng.integers(0, height - 80)
            rgb[y:y + rng.integers(20, 80), x:x + rng.integers(20, 80)] = rng.uniform(0, 255, 3)
        rgb = np.clip(rgb + rng.normal(0, 12, rgb.shape), 0, 255).astype(np.uint8)
        data = io.BytesIO()
        Image.fromarray(rgb).save(data, "JPEG", quality=90)
        frames.append(data.getvalue())
    return frames


async def drive(client: ClientSession, frames: list[bytes], instruction: str) -> list[tuple[float, float]]:
    """One robot: a session, one frame per step; (client seconds, server seconds) per step."""

    async def open_session() -> str:
        async with client.post("/sessions", json={"instruction": instruction}) as reply:
            return (await reply.json())["session"]

    session, timings = await open_session(), []
    for frame in frames:
        started = time.perf_counter()
        async with client.post(f"/sessions/{session}/frames", data=frame,
                               headers={"Content-Type": "image/jpeg"}) as reply:
            body = await reply.json()
        waited = time.perf_counter() - started
        if reply.status != 200:
            raise RuntimeError(f"frame refused: {reply.status} {body}")
        timings.append((waited, body["latency_ms"] / 1000))
        if body["done"]:  # the model said STOP: a new episode, so every frame is a step
            session = await open_session()
    await client.delete(f"/sessions/{session}")
    return timings


async def measure(server: RobotServer, frames: list[bytes], robots: int, rounds: int):
    """``rounds`` rounds, each one HTTP episode per robot and one direct-agent episode, the order
    alternating, so a drift in the machine's load falls on both alike. Returns the HTTP
    (client, server) seconds and the direct seconds, per step."""
    runner = web.AppRunner(make_app(server), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    over_http, direct = [], []
    try:
        async with ClientSession(f"http://127.0.0.1:{runner.addresses[0][1]}") as client:
            await drive(client, frames[:2], "warm up")
            for round_ in range(rounds):
                if round_ % 2:
                    direct += direct_agent(server, frames)
                runs = await asyncio.gather(*(drive(client, frames, f"walk to door number {k}")
                                              for k in range(robots)))
                over_http += [timing for run in runs for timing in run]
                if not round_ % 2:
                    direct += direct_agent(server, frames)  # blocks the loop: nothing else is running
    finally:
        await runner.cleanup()
    return over_http, direct


def direct_agent(server: RobotServer, frames: list[bytes]) -> list[float]:
    """The baseline: decode + ``agent.act`` per frame, no HTTP, no threads; seconds per step."""
    from fnav_train.serve.server import decode_frame

    session = server.open_session("walk to door number 0")
    timings = []
    for frame in frames:
        started = time.perf_counter()
        server.act(session, decode_frame(frame))
        timings.append(time.perf_counter() - started)
        if session.stopped_at is not None:
            server.close_session(session.id)
            session = server.open_session("walk to door number 0")
    server.close_session(session.id)
    return timings


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, help="an exported model directory (default: a tiny random one)")
    parser.add_argument("--tokenizer", help="its tokenizer.json (default: MODEL/tokenizer.json)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--frames", type=int, default=20, help="frames per robot (default %(default)s)")
    parser.add_argument("--robots", type=int, default=1, help="concurrent sessions (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of HTTP + direct episodes (default %(default)s)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--min-pixels", type=int)
    parser.add_argument("--max-pixels", type=int)
    parser.add_argument("--vggt-width", type=int)
    args = parser.parse_args()
    options = {k: v for k, v in dict(min_pixels=args.min_pixels, max_pixels=args.max_pixels,
                                     vggt_width=args.vggt_width).items() if v is not None}
    frames = camera_frames(args.frames, args.width, args.height, seed=0)
    with tempfile.TemporaryDirectory() as scratch:
        model_dir = args.model if args.model is not None else tiny_export(Path(scratch))
        server = RobotServer.from_model_dir(model_dir, device=args.device, tokenizer=args.tokenizer,
                                            max_steps=10**6, max_sessions=args.robots + 1, **options)
        try:
            started = time.perf_counter()
            timings, direct = asyncio.run(measure(server, frames, args.robots, args.rounds))
            total = time.perf_counter() - started
        finally:
            server.close()
    direct = [seconds * 1000 for seconds in direct]
    client = [c * 1000 for c, _ in timings]
    served = [s * 1000 for _, s in timings]
    overhead = [c - s for c, s in zip(client, served)]
    parameters = sum(p.numel() for p in server.model.parameters())
    print(f"model: {args.model or 'tiny random export'} ({parameters / 1e6:.1f}M parameters) on {server.device}, "
          f"torch threads {torch.get_num_threads()}; {args.robots} robot(s) x {args.frames} frames of "
          f"{args.width}x{args.height} JPEG (mean {statistics.mean(map(len, frames)) / 1e3:.0f} KB); prompt "
          f"images {options or 'as released'}")
    print(f"{'per step (ms)':<34}{'median':>10}{'p90':>10}{'mean':>10}")
    for name, values in (("client: post -> action", client), ("server: latency_ms", served),
                         ("difference (HTTP, JSON, loopback)", overhead),
                         ("baseline: decode + agent.act", direct)):
        print(f"{name:<34}{statistics.median(values):>10.1f}{percentile(values, 90):>10.1f}"
              f"{statistics.mean(values):>10.1f}")
    print(f"{len(timings)} steps over HTTP and {len(direct)} direct in {total:.1f} s ({args.rounds} rounds, warm-up "
          "included)")


if __name__ == "__main__":
    main()
