"""`fnav-train serve`: the robot inference server, driven over real loopback HTTP with aiohttp's
client, on a tiny random-weight model exported to a temporary directory."""

from __future__ import annotations

import asyncio
import io
import threading
import time

import numpy as np
import pytest
import torch

pytest.importorskip("fnav_data")
aiohttp = pytest.importorskip("aiohttp")
from aiohttp import web  # noqa: E402
from PIL import Image  # noqa: E402

from fnav_data.pixels import decode_rgb  # noqa: E402
from fnav_data._core import DEFAULT_PROMPT  # noqa: E402
from fnav_data.text import DEFAULT_SYSTEM_PROMPT  # noqa: E402
from fnav_train import FutureNavModel, cli  # noqa: E402
from fnav_train.actions import ACTION_NAMES, STOP  # noqa: E402
from fnav_train.serve.agent import FutureNavAgent  # noqa: E402
from fnav_train.model.export import export_released, exported_prompt, load_exported  # noqa: E402
from fnav_train.serve.server import SERVER_KEY, RobotServer, decode_frame, make_app  # noqa: E402
from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config  # noqa: E402
from fnav_train.model.word_tokenizer import build_word_tokenizer  # noqa: E402
from serve_fuzz import BAD_SESSION_BODIES, damaged_frames  # noqa: E402

# Small prompt images and answers, so a step takes milliseconds on a CPU.
AGENT_OPTIONS = dict(min_pixels=32 * 32, max_pixels=64 * 64, vggt_width=56, max_new_tokens=4)
MAX_STEPS = 4  # the agent says STOP at frame MAX_STEPS + 1
INSTRUCTION = "walk past the sofa and stop at the door"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """What `fnav-train export` writes for a tiny run, plus a tokenizer.json (here the tiny one)."""
    qwen = tiny_qwen3vl_config(vision_depth=1, patch_size=16)  # 16: the loader's patch size
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config())
    out = tmp_path_factory.mktemp("serve") / "model"
    export_released(model, out)
    build_word_tokenizer().save(str(out / "tokenizer.json"))
    return out


@pytest.fixture(scope="module")
def loaded(model_dir):
    """The export loaded once, with its tokenizer: shared by the servers of most tests."""
    from fnav_data.text import ChatTokenizer

    model, _ = load_exported(model_dir)
    return model.eval(), ChatTokenizer(str(model_dir / "tokenizer.json"))


@pytest.fixture
def make_server(loaded, model_dir):
    servers = []

    def build(model=None, **settings) -> RobotServer:
        shared, chat = loaded
        server = RobotServer(shared if model is None else model, chat, model_dir=model_dir,
                             **{"max_steps": MAX_STEPS, **AGENT_OPTIONS, **settings})
        servers.append(server)
        return server

    yield build
    for server in servers:
        server.close()


def jpeg_frames(count: int, seed: int, size=(64, 48)) -> list[bytes]:
    """Camera-like frames: a smooth gradient with noise, as JPEG bytes."""
    rng = np.random.default_rng(seed)
    width, height = size
    frames = []
    for _ in range(count):
        ramp = np.linspace(0, 255, width)[None, :, None] * rng.uniform(0.2, 1.0, (1, 1, 3))
        rgb = np.clip(ramp + rng.normal(0, 40, (height, width, 3)), 0, 255).astype(np.uint8)
        data = io.BytesIO()
        Image.fromarray(rgb).save(data, "JPEG", quality=90)
        frames.append(data.getvalue())
    return frames


def reference_run(model, model_dir, instruction: str, frames: list[bytes], episode_id=None, max_steps=MAX_STEPS):
    """A FutureNavAgent run directly (no server) on the same decoded frames: (actions, texts)."""
    agent = FutureNavAgent(model, str(model_dir / "tokenizer.json"), max_steps=max_steps, **AGENT_OPTIONS)
    agent.reset(instruction, episode_id=episode_id)
    actions = []
    for frame in frames:
        actions.append(agent.act(decode_rgb(frame)))
        if actions[-1] == STOP:
            break
    return actions, agent.texts


def over_http(server: RobotServer, scenario, **app_options):
    """Serves ``server`` on 127.0.0.1 (a free port) and runs ``scenario(client)`` against it."""

    async def main():
        runner = web.AppRunner(make_app(server, **app_options))
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        port = runner.addresses[0][1]
        try:
            async with aiohttp.ClientSession(f"http://127.0.0.1:{port}") as client:
                return await scenario(client)
        finally:
            await runner.cleanup()

    return asyncio.run(main())


async def call(client, method: str, path: str, **kwargs) -> tuple[int, dict]:
    async with client.request(method, path, **kwargs) as reply:
        assert reply.content_type == "application/json", (method, path, await reply.text())
        return reply.status, await reply.json()


async def open_session(client, instruction: str = INSTRUCTION, **extra) -> str:
    status, body = await call(client, "POST", "/sessions", json={"instruction": instruction, **extra})
    assert status == 201 and body["step"] == 0, body
    return body["session"]


async def post_frame(client, session: str, frame: bytes, content_type: str = "image/jpeg") -> tuple[int, dict]:
    return await call(client, "POST", f"/sessions/{session}/frames", data=frame,
                      headers={"Content-Type": content_type})


async def post_until_stop(client, session: str, frames: list[bytes]) -> list[dict]:
    """Posts ``frames`` one at a time, each answered 200, until the one answered STOP; the replies."""
    replies = []
    for frame in frames:
        status, reply = await post_frame(client, session, frame)
        assert status == 200, reply
        replies.append(reply)
        if reply["done"]:
            break
    return replies


# ----------------------------------------------------------------------------- frames
def test_decode_frame_gives_the_pixels_the_training_frames_decode_to_as_rgb_uint8():
    jpeg = jpeg_frames(1, seed=3)[0]
    rgb = decode_frame(jpeg)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3)
    np.testing.assert_array_equal(rgb, decode_rgb(jpeg))  # the loader's decoder, not Pillow's
    pillow = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB")).astype(int)
    assert np.abs(rgb.astype(int) - pillow).mean() < 2  # the same picture, up to the decoders' rounding
    grey = np.arange(12 * 10, dtype=np.uint8).reshape(10, 12)
    png = io.BytesIO()
    Image.fromarray(grey).save(png, "PNG")
    np.testing.assert_array_equal(decode_frame(png.getvalue()), np.repeat(grey[..., None], 3, axis=-1))


# ----------------------------------------------------------------------------- an episode
def test_an_episode_over_http_acts_exactly_like_the_agent_run_directly(model_dir):
    server = RobotServer.from_model_dir(model_dir, device="cpu", max_steps=MAX_STEPS, **AGENT_OPTIONS)
    frames = jpeg_frames(MAX_STEPS + 2, seed=0)

    async def scenario(client):
        status, health = await call(client, "GET", "/health")
        assert status == 200 and health["model"] == str(model_dir) and health["device"] == "cpu"
        assert health["sessions"] == 0
        memory = health["memory"]
        assert memory["rss_bytes"] > 0 and (memory["heap_in_use_bytes"] is None or memory["heap_in_use_bytes"] > 0)
        session = await open_session(client, episode_id="ep-7")
        assert (await call(client, "GET", "/health"))[1]["sessions"] == 1
        replies = await post_until_stop(client, session, frames)
        status, after_stop = await post_frame(client, session, frames[-1])
        assert status == 409 and "STOP" in after_stop["error"], after_stop
        status, closed = await call(client, "DELETE", f"/sessions/{session}")
        assert status == 200 and closed == {"session": session, "steps": len(replies)}
        for method, path in (("POST", f"/sessions/{session}/frames"), ("DELETE", f"/sessions/{session}")):
            status, gone = await call(client, method, path, data=frames[0])
            assert status == 404 and session in gone["error"], gone
        assert (await call(client, "GET", "/health"))[1]["sessions"] == 0
        return replies

    try:
        replies = over_http(server, scenario)
    finally:
        server.close()
    assert [r["step"] for r in replies] == list(range(1, len(replies) + 1))
    assert len(replies) <= MAX_STEPS + 1 and replies[-1]["action"] == STOP  # the step limit forces STOP at 5
    for reply in replies:
        assert 0 <= reply["action"] <= 3 and reply["action_name"] == ACTION_NAMES[reply["action"]]
        assert reply["done"] == (reply["action"] == STOP) and reply["latency_ms"] > 0
    # The server's path (HTTP, native decoding, the worker thread) changes nothing: the same
    # actions and the same raw answers as the agent fed the decoded frames directly.
    reference_model, _ = load_exported(model_dir)
    actions, texts = reference_run(reference_model, model_dir, INSTRUCTION, frames, episode_id="ep-7")
    assert [r["action"] for r in replies] == actions
    assert [r["text"] for r in replies] == texts
    assert any(texts), "the tiny model answered nothing: the comparison of texts would be empty"


def test_a_long_session_keeps_its_jpegs_and_a_bounded_number_of_encoded_frames(make_server, model_dir):
    """Memory per session does not grow with the episode beyond the robot's JPEG bytes, and the
    frames encoded again from them give the answers of an agent that kept everything."""
    qwen = tiny_qwen3vl_config(vision_depth=1, patch_size=16)
    torch.manual_seed(1)  # the released fusion: what released checkpoints and their exports use
    model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config(fusion_mode="released")).eval()
    server = make_server(model=model, max_steps=40, max_history=2)  # a prompt shows 3 frames
    frames = jpeg_frames(14, seed=6)

    async def scenario(client):
        session = await open_session(client)
        replies, kept = [], []
        for frame in frames:
            status, reply = await post_frame(client, session, frame)
            assert status == 200, reply
            replies.append(reply)
            kept.append((await call(client, "GET", "/health"))[1]["kept_bytes"])
        return replies, kept

    replies, kept = over_http(server, scenario)
    growth = [after - before - len(frame) for before, after, frame in zip(kept[3:], kept[4:], frames[4:])]
    assert max(growth) <= 3 * 8, growth  # the frame's bytes and its 3-number grid, from the bound on
    agent = FutureNavAgent(model, str(model_dir / "tokenizer.json"), max_steps=40, max_history=2, **AGENT_OPTIONS)
    agent.reset(INSTRUCTION)
    assert [r["action"] for r in replies] == [agent.act(decode_rgb(frame)) for frame in frames]
    assert [r["text"] for r in replies] == agent.texts


def test_interleaved_sessions_are_independent(make_server, loaded, model_dir):
    server = make_server()
    episodes = {"a": ("go left at the table", jpeg_frames(MAX_STEPS, seed=1)),
                "b": ("turn right and wait by the window", jpeg_frames(MAX_STEPS, seed=2))}

    async def scenario(client):
        sessions = {name: await open_session(client, instruction) for name, (instruction, _) in episodes.items()}
        replies = {name: [] for name in episodes}
        for step in range(MAX_STEPS):
            for name, (_, frames) in episodes.items():
                status, reply = await post_frame(client, sessions[name], frames[step])
                assert status == 200, reply
                replies[name].append(reply)
        return replies

    replies = over_http(server, scenario)
    for name, (instruction, frames) in episodes.items():
        assert [r["step"] for r in replies[name]] == list(range(1, MAX_STEPS + 1)), name
        actions, texts = reference_run(loaded[0], model_dir, instruction, frames)
        assert [r["action"] for r in replies[name]] == actions[:MAX_STEPS], name
        assert [r["text"] for r in replies[name]] == texts[:MAX_STEPS], name


def health_batches(health: dict) -> dict[int, int]:
    return {int(size): calls for size, calls in health["batches"].items()}


#: Robots of one fleet: instructions of different lengths, episodes of different lengths, cameras
#: of different sizes (so prompts of different lengths and image grids share a batch).
FLEET = [("go left at the table", 7, (64, 48)),
         ("turn right and wait by the window", 5, (48, 64)),
         ("walk down the long hall past the two doors on your left and stop in front of the stairs", 6, (80, 60)),
         ("stop", 3, (64, 48)),
         ("find the kitchen", 7, (96, 64))]


def test_concurrent_sessions_are_answered_in_batches_each_exactly_as_alone(make_server, loaded, model_dir):
    server = make_server(max_steps=40, max_batch=4, batch_window=0.05)
    episodes = [(instruction, jpeg_frames(count, seed=20 + k, size=size))
                for k, (instruction, count, size) in enumerate(FLEET)]

    async def robot(client, instruction, frames):
        return await post_until_stop(client, await open_session(client, instruction, episode_id=instruction), frames)

    async def scenario(client):
        replies = await asyncio.gather(*(robot(client, instruction, frames) for instruction, frames in episodes))
        return replies, (await call(client, "GET", "/health"))[1]

    replies, health = over_http(server, scenario)
    for (instruction, frames), served in zip(episodes, replies):
        actions, texts = reference_run(loaded[0], model_dir, instruction, frames, episode_id=instruction,
                                       max_steps=40)
        assert [r["action"] for r in served] == actions, instruction
        assert [r["text"] for r in served] == texts, instruction
        assert [r["step"] for r in served] == list(range(1, len(actions) + 1))
    batches = health_batches(health)
    assert sum(size * calls for size, calls in batches.items()) == sum(map(len, replies))
    assert max(batches) == 4 and health["max_batch"] == 4 and health["split_batches"] == 0, health
    assert health["batch_window_ms"] == 50


def test_the_batch_window_waits_only_for_frames_expected_within_it(make_server):
    """The first frame waits for the frames the server expects within the window (a fleet's,
    answered together; a body arriving; the next episode of a robot answered STOP) and for
    nothing else: not for a robot streaming at a camera's rate whose frame is not due yet, nor
    for one overdue by more than the window or one trickling its body."""
    from fnav_train.serve.server import FrameStep, StepBatcher

    server = make_server(batch_window=0.010)
    batcher = StepBatcher(server)
    now = time.monotonic()
    deadline = now + server.batch_window

    def session(answered_ago: float, reply_gap: float = 0.0, receiving_for: float | None = None):
        opened = server.open_session(INSTRUCTION)
        opened.answered_at, opened.reply_gap = now - answered_ago, reply_gap
        if receiving_for is not None:
            opened.busy, opened.frame_started = True, now - receiving_for
        return opened

    frame = jpeg_frames(1, seed=0)[0]
    first = session(0.001, receiving_for=0.0005)
    batcher.waiting.append((FrameStep(first, encoded=frame), None))
    assert batcher._expected_until(now, deadline) is None  # a lone robot's batch starts at once
    session(0.100, reply_gap=0.450)  # a camera-rate robot, due in 350 ms
    session(5.0, reply_gap=0.002)  # answered 5 s ago, silent since
    session(2.0, receiving_for=1.0)  # trickling its body
    assert batcher._expected_until(now, deadline) is None
    arriving = session(0.004, receiving_for=0.003)  # its body is arriving
    arriving_until = arriving.frame_started + server.batch_window
    assert batcher._expected_until(now, deadline) == pytest.approx(arriving_until, abs=1e-9)
    answered = session(0.001, reply_gap=0.002, receiving_for=0.050)  # answered with the first one: due in 1 ms
    assert answered.busy  # its reply not sent yet: still answered, not arriving
    assert batcher._expected_until(now, deadline) == pytest.approx(arriving_until, abs=1e-9)
    batcher.waiting.append((FrameStep(arriving, encoded=frame), None))  # it arrived; the other is due in 1 ms
    assert batcher._expected_until(now, deadline) == pytest.approx(deadline, abs=1e-9)
    batcher.waiting.append((FrameStep(answered, encoded=frame), None))
    assert batcher._expected_until(now, deadline) is None
    stopped = session(0.002, reply_gap=0.001)  # STOP was its answer: its robot's next episode is due
    stopped.stopped_at = 3
    assert batcher._expected_until(now, deadline) == pytest.approx(stopped.next_frame_at() + server.batch_window,
                                                                   abs=1e-9)


def test_a_lone_robot_does_not_wait_for_the_batch_window(make_server):
    server = make_server(max_steps=40, batch_window=2.0)
    frames = jpeg_frames(3, seed=3)

    async def scenario(client):
        session = await open_session(client)
        replies = [(await post_frame(client, session, frame))[1] for frame in frames]
        return replies, (await call(client, "GET", "/health"))[1]

    started = time.monotonic()
    replies, health = over_http(server, scenario)
    assert time.monotonic() - started < 2.0, replies  # a window's wait would be 2 s a frame
    assert all(reply["latency_ms"] < 1000 for reply in replies), replies
    assert health_batches(health) == {1: 3}, health


def test_a_batch_that_fails_leaves_every_episode_as_it_was(loaded, model_dir, monkeypatch):
    """The model failing on a batch (here in the language model, after every frame of the batch
    was encoded and streamed) puts each episode back: answered again, alone or batched, each goes
    on as an episode that never saw the failed call."""
    from fnav_train.serve import agent as agent_module

    def make_agent():
        return FutureNavAgent(loaded[0], str(model_dir / "tokenizer.json"), max_steps=40, **AGENT_OPTIONS)

    agent, reference = make_agent(), make_agent()
    fleet = FLEET[:3]
    episodes = [agent.start(instruction) for instruction, _, _ in fleet]
    alone = [reference.start(instruction) for instruction, _, _ in fleet]
    frames = [[decode_rgb(frame) for frame in jpeg_frames(4, seed=40 + k, size=size)]
              for k, (_, _, size) in enumerate(fleet)]
    agent.act_batch(episodes, [shots[0] for shots in frames])

    def out_of_memory(*args, **kwargs):
        raise RuntimeError("out of memory (simulated)")

    with monkeypatch.context() as patched:
        patched.setattr(agent_module, "predict_action", out_of_memory)
        with pytest.raises(RuntimeError, match="out of memory"):
            agent.act_batch(episodes, [shots[1] for shots in frames])
    assert [episode.step for episode in episodes] == [1, 1, 1]
    assert [len(episode.texts) for episode in episodes] == [1, 1, 1]
    for step in range(1, 4):
        agent.act_batch(episodes, [shots[step] for shots in frames])
    for episode, reference_episode, shots in zip(episodes, alone, frames):
        for rgb in shots:
            reference.act_batch([reference_episode], [rgb])
        assert episode.texts == reference_episode.texts and episode.step == 4


def test_a_batch_the_model_fails_on_is_answered_a_frame_at_a_time_as_alone(make_server, loaded, model_dir,
                                                                         monkeypatch):
    from fnav_train.serve import agent as agent_module

    real = agent_module.predict_action

    def fails_on_batches(model, batch, *args, **kwargs):  # a batch too large for the card, say
        if batch["input_ids"].shape[0] > 1:
            raise RuntimeError("out of memory (simulated)")
        return real(model, batch, *args, **kwargs)

    monkeypatch.setattr(agent_module, "predict_action", fails_on_batches)
    server = make_server(max_steps=40, batch_window=0.3)
    episodes = [(instruction, jpeg_frames(3, seed=50 + k, size=(64, 48))) for k, (instruction, _, _) in
                enumerate(FLEET[:3])]

    async def scenario(client):
        sessions = [await open_session(client, instruction) for instruction, _ in episodes]
        replies = [[] for _ in sessions]
        for step in range(3):
            answered = await asyncio.gather(*(post_frame(client, session, frames[step])
                                              for session, (_, frames) in zip(sessions, episodes)))
            for row, (status, reply) in enumerate(answered):
                assert status == 200, reply
                replies[row].append(reply)
        return replies, (await call(client, "GET", "/health"))[1]

    replies, health = over_http(server, scenario)
    assert health["split_batches"] >= 1 and set(health_batches(health)) == {1}, health
    monkeypatch.setattr(agent_module, "predict_action", real)
    for (instruction, frames), served in zip(episodes, replies):
        actions, texts = reference_run(loaded[0], model_dir, instruction, frames, max_steps=40)
        assert [(r["action"], r["text"]) for r in served][: len(actions)] == list(zip(actions, texts)), instruction


def test_a_frame_the_pixel_path_refuses_is_taken_out_of_its_batch_and_the_others_answered_as_alone(
        make_server, loaded, model_dir):
    server = make_server(max_steps=40, batch_window=0.3)  # every first frame joins one batch
    broken = corrupt_png_body()  # its header checks on arrival; it fails to decode in the batch
    episodes = [(instruction, jpeg_frames(count, seed=30 + k, size=size))
                for k, (instruction, count, size) in enumerate(FLEET[:3])]

    async def scenario(client):
        sessions = [await open_session(client, instruction) for instruction, _ in episodes]
        bad = await open_session(client, "a robot with a broken camera")
        first = await asyncio.gather(post_frame(client, bad, broken, "image/png"),
                                     *(post_frame(client, session, frames[0])
                                       for session, (_, frames) in zip(sessions, episodes)))
        rest = []
        for session, (_, frames), (_, reply) in zip(sessions, episodes, first[1:]):
            rest.append([reply] + [(await post_frame(client, session, frame))[1] for frame in frames[1:]])
        return first, rest, bad, (await call(client, "GET", "/health"))[1]

    first, rest, bad, health = over_http(server, scenario)
    status, error = first[0]
    assert status == 400 and "(64x48) cannot be used" in error["error"] and "CRC" in error["error"], error
    assert all(status == 200 for status, _ in first[1:]), first
    # The four first frames were one batch: the refused one taken out, the other three one call.
    assert health_batches(health)[3] >= 1 and 4 not in health_batches(health), health
    assert health["split_batches"] == 0, health
    assert server.sessions[bad].steps == 0
    for (instruction, frames), served in zip(episodes, rest):
        actions, texts = reference_run(loaded[0], model_dir, instruction, frames, max_steps=40)
        served = served[: len(actions)]
        assert [r["action"] for r in served] == actions and [r["text"] for r in served] == texts, instruction


# ----------------------------------------------------------------------------- refusals
def corrupt_png_body() -> bytes:
    """A 64x48 PNG whose header is sound and whose image data is damaged (a CRC error)."""
    data = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(data, "PNG")
    data = bytearray(data.getvalue())
    start = data.index(b"IDAT") + 4
    data[start + 10: start + 40] = bytes(byte ^ 0xFF for byte in data[start + 10: start + 40])
    return bytes(data)


def test_a_frame_too_flat_for_the_spatial_fusion_is_refused_on_arrival_and_the_session_goes_on(make_server):
    # The hostile soak found it: a damaged JPEG header claiming 6221x961 decoded, and its VGGT crop
    # (one patch row at width 56) reached the 2x2 spatial merge, which raised: answered 500.
    server = make_server(max_steps=40)
    flat = jpeg_frames(1, seed=5, size=(64, 16))[0]  # 56 wide: 14 rows, one patch row
    good = jpeg_frames(2, seed=6)

    async def scenario(client):
        session = await open_session(client)
        refused = await post_frame(client, session, flat)
        answered = [await post_frame(client, session, frame) for frame in good]
        return session, refused, answered

    session, (status, error), answered = over_http(server, scenario)
    assert status == 400 and "64x16" in error["error"] and "merges 2x2" in error["error"], error
    assert [status for status, _ in answered] == [200, 200] and server.sessions[session].steps == 2
    assert server.batch_sizes() == {1: 2}  # the refused frame never reached the model


def test_the_agent_refuses_a_frame_too_flat_for_the_spatial_fusion_before_it_changes(loaded, model_dir):
    from fnav_data import ImageError

    model, chat = loaded
    agent = FutureNavAgent(model, chat, **AGENT_OPTIONS)
    episodes = [agent.start(INSTRUCTION), agent.start(INSTRUCTION)]
    frames = [decode_frame(jpeg_frames(1, seed=7)[0]), np.zeros((16, 64, 3), np.uint8)]
    with pytest.raises(ImageError, match="merges 2x2") as raised:
        agent.act_batch(episodes, frames)
    assert raised.value.image == 1
    assert [episode.step for episode in episodes] == [0, 0]
    assert agent.frame_problem(64, 48) is None and agent.frame_problem(64, 32) is None  # two patch rows


def test_bad_requests_are_refused_with_json_errors_and_count_no_frame(make_server):
    server = make_server()
    good = jpeg_frames(1, seed=4)[0]
    limit = len(good) + 100

    async def chunks():  # a body without Content-Length, over the limit
        for _ in range(4):
            yield b"\xff" * limit

    async def scenario(client):
        for body in ({}, {"instruction": "   "}, {"instruction": 3}, ["go"]):
            status, error = await call(client, "POST", "/sessions", json=body)
            assert status == 400 and "instruction" in error["error"], (body, error)
        status, error = await call(client, "POST", "/sessions", data=b"{not json",
                                   headers={"Content-Type": "application/json"})
        assert status == 400 and "JSON" in error["error"], error
        session = await open_session(client)

        status, error = await post_frame(client, session, b"these bytes are not an image" * 4)
        assert status == 400 and "not a JPEG or PNG" in error["error"], error
        status, error = await post_frame(client, session, good[: len(good) // 2])  # a truncated JPEG
        assert status == 400 and "could not be decoded" in error["error"], error
        status, error = await post_frame(client, session, b"")
        assert status == 400 and "empty" in error["error"], error
        bomb = bytearray(good)  # a header claiming 4096x4096 over a 64x48 frame's data: not a grey frame
        sof = bomb.index(b"\xff\xc0")
        bomb[sof + 5:sof + 9] = (4096).to_bytes(2, "big") * 2
        status, error = await post_frame(client, session, bytes(bomb))
        assert status == 400 and "4096x4096" in error["error"] and "bytes of image data" in error["error"], error
        status, error = await post_frame(client, session, good + b"\0" * 200)
        assert status == 413 and str(limit) in error["error"], error
        status, error = await post_frame(client, session, chunks())
        assert status == 413 and str(limit) in error["error"], error
        status, error = await post_frame(client, session, good, content_type="text/plain")
        assert status == 415 and "image/jpeg" in error["error"], error
        status, error = await post_frame(client, "0123456789abcdef", good)
        assert status == 404 and "no session 0123456789abcdef" in error["error"], error
        status, error = await call(client, "GET", "/nowhere")
        assert status == 404 and "/nowhere" in error["error"], error
        status, error = await call(client, "GET", "/sessions")
        assert status == 405 and error["error"], error
        # None of that counted as a frame: the episode starts at step 1.
        status, reply = await post_frame(client, session, good)
        assert status == 200 and reply["step"] == 1, reply

    over_http(server, scenario, max_frame_bytes=limit)


def test_hostile_bodies_get_4xx_never_500_and_leave_the_server_serving(make_server):
    """The fuzz suite's surface for the server (seeded): damaged frames (a byte changed, cut
    short, a header's size changed) and malformed session requests; every answer is a JSON 2xx or
    4xx, sessions are as their answered frames left them, and a normal episode still runs."""
    server = make_server(max_steps=1000)
    good = jpeg_frames(1, seed=8)[0]
    frames = damaged_frames(26, good, 60)
    sessions = [*BAD_SESSION_BODIES, {"instruction": "go", "extra": [[[[[[[[]]]]]]]]}]

    async def scenario(client):
        seen = {}
        for body in sessions:
            status, reply = await call(client, "POST", "/sessions", json=body)
            assert status in (201, 400), (body, status, reply)
        session = await open_session(client)
        answered = 0
        for frame in frames:
            status, reply = await post_frame(client, session, frame)
            seen[status] = seen.get(status, 0) + 1
            assert status in (200, 400, 413), (status, reply)
            answered += status == 200
            assert status != 200 or reply["step"] == answered, reply  # only answered frames count
        status, reply = await post_frame(client, session, good)
        assert status in (200, 400), reply  # 400: its first answered frame fixed another size
        other = await open_session(client)
        status, reply = await post_frame(client, other, good)
        assert status == 200 and reply["step"] == 1, reply
        return seen

    seen = over_http(server, scenario)
    assert seen.get(400, 0) > 20 and 500 not in seen, seen


def test_a_frame_while_the_previous_one_is_answered_is_refused_and_the_loop_keeps_serving(make_server):
    server = make_server()
    frame = jpeg_frames(1, seed=5)[0]
    model_free = threading.Event()

    async def scenario(client):
        session = await open_session(client)
        server.model_executor.submit(model_free.wait)  # the model thread is busy with another robot's step
        first = asyncio.create_task(post_frame(client, session, frame))
        while not server.sessions[session].busy:
            await asyncio.sleep(0.005)
        status, health = await call(client, "GET", "/health")  # answered while the model is occupied
        assert status == 200 and health["sessions"] == 1
        status, error = await post_frame(client, session, frame)
        assert status == 409 and "previous frame" in error["error"], error
        model_free.set()
        status, reply = await first
        assert status == 200 and reply["step"] == 1, reply

    try:
        over_http(server, scenario)
    finally:
        model_free.set()


def test_the_session_limit_answers_503_until_one_is_closed(make_server):
    server = make_server(max_sessions=2)

    async def scenario(client):
        first = await open_session(client)
        await open_session(client)
        status, error = await call(client, "POST", "/sessions", json={"instruction": INSTRUCTION})
        assert status == 503 and "all 2 sessions" in error["error"], error
        assert (await call(client, "DELETE", f"/sessions/{first}"))[0] == 200
        await open_session(client)

    over_http(server, scenario)


# ----------------------------------------------------------------------------- hostile input
def test_long_instructions_and_deep_json_are_refused_at_once_naming_the_limit(make_server, caplog):
    server = make_server(max_instruction_tokens=40)

    async def scenario(client):
        started = time.perf_counter()
        status, error = await call(client, "POST", "/sessions", json={"instruction": "go left " * 25_000})
        assert status == 413 and str(64 * 1024) in error["error"], error  # 200 kB: over the JSON body limit
        status, error = await call(client, "POST", "/sessions", json={"instruction": "x" * 17_000})
        assert status == 400 and "17000 bytes" in error["error"] and str(16 * 1024) in error["error"], error
        status, error = await call(client, "POST", "/sessions", json={"instruction": "go left and stop " * 20})
        assert status == 400 and "tokens, more than the limit of 40" in error["error"], error
        deep = b"[" * 20_000 + b"]" * 20_000
        status, error = await call(client, "POST", "/sessions", data=deep,
                                   headers={"Content-Type": "application/json"})
        assert status == 400 and "nested too deeply" in error["error"], error
        assert time.perf_counter() - started < 10  # refused, not worked on
        assert server.sessions == {}
        with caplog.at_level("INFO", logger="fnav_train.serve.server"):
            await open_session(client, "left " * 7)  # 35 bytes under the token limit: taken, logged short
            long_ok = "stop " + "a" * 3000
            await open_session(client, long_ok)
        assert all(len(record.getMessage()) < 400 for record in caplog.records), caplog.records

    over_http(server, scenario)


def test_a_frame_of_another_size_is_refused_and_leaves_the_session_as_it_was(make_server, loaded, model_dir):
    server = make_server()
    landscape = jpeg_frames(3, seed=8, size=(64, 48))
    portrait = jpeg_frames(1, seed=9, size=(48, 64))[0]
    broken = corrupt_png_body()

    async def scenario(client):
        session = await open_session(client)
        status, error = await post_frame(client, session, broken, "image/png")
        assert status == 400 and "(64x48) cannot be used" in error["error"], error  # the pixel path's refusal
        assert (await post_frame(client, session, landscape[0]))[0] == 200
        status, error = await post_frame(client, session, portrait)
        assert status == 400 and "48x64" in error["error"] and "64x48" in error["error"], error
        replies = [await post_frame(client, session, frame) for frame in landscape[1:]]
        assert [(status, reply["step"]) for status, reply in replies] == [(200, 2), (200, 3)], replies
        status, closed = await call(client, "DELETE", f"/sessions/{session}")
        assert closed["steps"] == 3, closed
        return [reply["action"] for _, reply in replies]

    actions = over_http(server, scenario)
    reference, _ = reference_run(loaded[0], model_dir, INSTRUCTION, landscape)
    assert actions == reference[1:3]  # the refused frames left no trace in the episode


def test_the_agent_refuses_a_frame_of_another_size_before_it_changes(loaded, model_dir):
    agent = FutureNavAgent(loaded[0], str(model_dir / "tokenizer.json"), max_steps=MAX_STEPS, **AGENT_OPTIONS)
    agent.reset(INSTRUCTION)
    agent.act(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match=r"shape \(64, 48, 3\) after frames of \(48, 64, 3\)"):
        agent.act(np.zeros((64, 48, 3), np.uint8))
    assert agent.step == 1 and len(agent.texts) == 1


def test_a_bearer_token_guards_every_route(make_server):
    server = make_server()

    async def scenario(client):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
            for method, path in (("GET", "/health"), ("POST", "/sessions"), ("DELETE", "/sessions/x")):
                async with client.request(method, path, headers=headers, json={"instruction": "go"}) as reply:
                    assert reply.status == 401 and reply.headers["WWW-Authenticate"] == "Bearer", (method, path)
                    assert "Bearer" in (await reply.json())["error"]
        auth = {"Authorization": "Bearer s3cret"}
        status, body = await call(client, "POST", "/sessions", json={"instruction": INSTRUCTION}, headers=auth)
        assert status == 201, body
        assert (await call(client, "GET", "/health", headers=auth))[0] == 200

    over_http(server, scenario, token="s3cret")


def test_serve_refuses_to_listen_beyond_loopback_without_a_token(model_dir, monkeypatch, capsys):
    from fnav_train.serve import server as serve

    tokens = []
    monkeypatch.setattr(serve.web, "run_app", lambda app, **kwargs: tokens.append(kwargs))
    monkeypatch.delenv(serve.TOKEN_ENVIRONMENT, raising=False)
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--host", "0.0.0.0"]) == 1
    assert "give it a bearer token (--token TOKEN or FNAV_SERVE_TOKEN" in capsys.readouterr().err
    assert tokens == []
    monkeypatch.setenv(serve.TOKEN_ENVIRONMENT, "from-the-environment")
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--host", "0.0.0.0"]) == 0
    assert "a bearer token required" in capsys.readouterr().out
    assert serve.is_loopback("127.0.0.1") and serve.is_loopback("::1") and serve.is_loopback("localhost")
    assert not serve.is_loopback("0.0.0.0") and not serve.is_loopback("gpu-server")


def test_a_trickled_body_times_out_and_frees_its_session(make_server):
    server = make_server()
    frame = jpeg_frames(1, seed=10)[0]

    async def trickle():
        for byte in frame[:20]:
            yield bytes([byte])
            await asyncio.sleep(0.1)

    async def scenario(client):
        session = await open_session(client)
        status, error = await post_frame(client, session, trickle())
        assert status == 408 and "0.3 s" in error["error"], error
        assert not server.sessions[session].busy
        status, reply = await post_frame(client, session, frame)
        assert status == 200 and reply["step"] == 1, reply

    over_http(server, scenario, body_timeout=0.3)


def test_a_frame_that_waits_too_long_for_the_model_is_answered_503_and_not_used(make_server):
    server = make_server(queue_timeout=0.3)
    frame = jpeg_frames(1, seed=12)[0]
    model_free = threading.Event()

    async def scenario(client):
        session = await open_session(client)
        server.model_executor.submit(model_free.wait)  # another robot's long step holds the model
        waiting = asyncio.create_task(post_frame(client, session, frame))
        await asyncio.sleep(0.6)
        model_free.set()
        status, error = await waiting
        assert status == 503 and "queue timeout of 0.3 s" in error["error"] and "send it again" in error["error"]
        assert server.sessions[session].steps == 0 and not server.sessions[session].busy
        status, reply = await post_frame(client, session, frame)
        assert status == 200 and reply["step"] == 1, reply

    over_http(server, scenario)


def test_delete_while_a_frame_is_answered_is_refused(make_server):
    server = make_server()
    frame = jpeg_frames(1, seed=11)[0]
    model_free = threading.Event()

    async def scenario(client):
        session = await open_session(client)
        server.model_executor.submit(model_free.wait)
        first = asyncio.create_task(post_frame(client, session, frame))
        while not server.sessions[session].busy:
            await asyncio.sleep(0.005)
        status, error = await call(client, "DELETE", f"/sessions/{session}")
        assert status == 409 and "answering a frame" in error["error"], error
        model_free.set()
        assert (await first)[0] == 200
        status, closed = await call(client, "DELETE", f"/sessions/{session}")
        assert status == 200 and closed["steps"] == 1

    try:
        over_http(server, scenario)
    finally:
        model_free.set()


def test_closing_drops_queued_steps_and_finishes_only_the_running_one(make_server):
    server = make_server()
    model_free = threading.Event()
    running = server.model_executor.submit(model_free.wait)
    queued = [server.model_executor.submit(time.sleep, 5) for _ in range(3)]
    closer = threading.Thread(target=server.close)
    started = time.perf_counter()
    closer.start()
    time.sleep(0.1)
    model_free.set()
    closer.join(timeout=10)
    assert not closer.is_alive() and time.perf_counter() - started < 3
    assert running.done() and all(future.cancelled() for future in queued)


def test_loading_an_export_reports_no_key_as_unexpected(model_dir, capfd):
    capfd.readouterr()
    load_exported(model_dir)
    err = capfd.readouterr().err
    assert "UNEXPECTED" not in err and "LOAD REPORT" not in err, err


# ----------------------------------------------------------------------------- expiry
def test_a_session_idle_past_the_timeout_expires_on_access(make_server):
    server = make_server(session_timeout=0.2)
    frame = jpeg_frames(1, seed=6)[0]

    async def scenario(client):
        session = await open_session(client)
        await asyncio.sleep(0.35)
        status, error = await post_frame(client, session, frame)
        assert status == 404 and "expired" in error["error"] and session in error["error"], error
        status, error = await call(client, "DELETE", f"/sessions/{session}")
        assert status == 404 and "expired" in error["error"], error

    over_http(server, scenario, cleanup_interval=60)  # no sweep in time: the access finds it idle


def test_the_sweep_drops_idle_sessions_but_not_ones_in_use(make_server):
    server = make_server(session_timeout=0.4)
    frames = jpeg_frames(3, seed=7)

    async def scenario(client):
        idle = await open_session(client)
        used = await open_session(client)
        start = time.monotonic()
        for frame in frames:  # never idle for 0.4 s, though the whole takes longer
            await asyncio.sleep(0.15)
            status, reply = await post_frame(client, used, frame)
            assert status == 200, reply
        assert time.monotonic() - start > 0.4
        status, health = await call(client, "GET", "/health")
        assert health["sessions"] == 1 and idle not in server.sessions and used in server.sessions
        status, error = await post_frame(client, idle, frames[0])
        assert status == 404 and "expired" in error["error"], error

    over_http(server, scenario, cleanup_interval=0.05)


# ----------------------------------------------------------------------------- the command
def test_serve_help_teaches_the_endpoints(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["serve", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for needed in ("POST   /sessions", "/sessions/ID/frames", "DELETE /sessions/ID", "GET    /health", "curl",
                   "urllib", "--max-frame-bytes", "--session-timeout", "409", "413", *ACTION_NAMES):
        assert needed in text, needed


def test_serve_command_defaults_are_the_servers():
    from fnav_train.serve import server as serve

    args = cli.build_parser().parse_args(["serve", "models/m"])
    assert (args.host, args.port, args.max_frame_bytes, args.session_timeout, args.max_sessions,
            args.queue_timeout, args.max_batch, args.batch_window, args.body_timeout) == (
        serve.DEFAULT_HOST, serve.DEFAULT_PORT, serve.DEFAULT_MAX_FRAME_BYTES, serve.DEFAULT_SESSION_TIMEOUT,
        serve.DEFAULT_MAX_SESSIONS, serve.DEFAULT_QUEUE_TIMEOUT, serve.DEFAULT_MAX_BATCH, serve.DEFAULT_BATCH_WINDOW,
        serve.DEFAULT_BODY_TIMEOUT)


def test_serve_command_builds_the_server_its_flags_ask_for(model_dir, monkeypatch, capsys):
    from fnav_train.serve import server as serve

    started = {}

    def fake_run_app(app, *, host, port, print):  # records instead of serving forever
        server = app[SERVER_KEY]
        started.update(host=host, port=port, max_steps=server.max_steps, timeout=server.session_timeout,
                       sessions=server.max_sessions, options=dict(server.agent_options),
                       system_prompt=server.chat.system_prompt, batch=(server.max_batch, server.batch_window),
                       user_template=server.chat.user_template)

    monkeypatch.setattr(serve.web, "run_app", fake_run_app)
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--port", "9001", "--max-steps", "3",
                     "--session-timeout", "30", "--max-sessions", "5", "--max-batch", "8", "--batch-window", "0.01",
                     "--pixel-threads", "3", "--min-pixels", "1024", "--max-pixels", "4096", "--vggt-width", "56"]) == 0
    assert started == dict(host="127.0.0.1", port=9001, max_steps=3, timeout=30.0, sessions=5,
                           options=dict(max_encoded_frames=9, threads=3, min_pixels=1024, max_pixels=4096,
                                        vggt_width=56),
                           system_prompt=DEFAULT_SYSTEM_PROMPT, batch=(8, 0.01), user_template=DEFAULT_PROMPT)
    printed = capsys.readouterr().out
    assert f"loaded {model_dir}" in printed and "/sessions" in printed
    # A model trained without a system turn (world-cpu.yaml) is served without one.
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--no-system-prompt"]) == 0
    assert started["system_prompt"] is None
    # A model whose prompt showed the step is served with its user template.
    template = "Step {step}: {instruction}"
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--user-template", template]) == 0
    assert started["user_template"] == template
    assert cli.main(["serve", str(model_dir), "--device", "cpu", "--user-template", "Step {step}"]) == 2
    assert "--user-template has no {instruction} placeholder" in capsys.readouterr().err


def test_an_export_that_keeps_its_runs_prompt_is_served_with_it_unless_told(model_dir, tmp_path):
    model, _ = load_exported(model_dir)
    template = "Step {step}: {instruction}"
    out = tmp_path / "prompted"
    export_released(model, out, prompt={"system_prompt": None, "user_template": template})
    build_word_tokenizer(user_template=template).save(str(out / "tokenizer.json"))
    assert exported_prompt(out) == {"system_prompt": None, "user_template": template}
    assert exported_prompt(model_dir) == {}  # none kept: the released prompt
    server = RobotServer.from_model_dir(out)
    told = RobotServer.from_model_dir(out, system_prompt="Be brief.", user_template="{instruction}")
    try:
        assert (server.chat.system_prompt, server.chat.user_template, server.chat.shows_step) == (None, template, True)
        assert (told.chat.system_prompt, told.chat.user_template) == ("Be brief.", "{instruction}")
    finally:
        server.close()
        told.close()
    config = out / "config.json"
    config.write_text(config.read_text().replace('"user_template": "Step {step}: {instruction}"', '"user_template": 3'))
    with pytest.raises(ValueError, match=r"config\.json: fnav_prompt must be"):
        exported_prompt(out)


def test_serve_command_names_a_missing_model_or_tokenizer(tmp_path, capsys):
    assert cli.main(["serve", str(tmp_path / "missing"), "--device", "cpu"]) == 1
    assert "is not a directory" in capsys.readouterr().err
    (tmp_path / "export").mkdir()
    assert cli.main(["serve", str(tmp_path / "export"), "--device", "cpu"]) == 1
    assert "no tokenizer.json" in capsys.readouterr().err
