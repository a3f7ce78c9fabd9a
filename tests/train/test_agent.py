"""The agent behaves like the released one: the history rule, one streamed frame per step with
the spatial cache trimmed to the first and last frames the release keeps, greedy decoding parsed
like the release, STOP at the step limit."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fnav_train import FutureNavModel
from fnav_train.actions import ACTION_NAMES, STOP, parse_action_text
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder

pytest.importorskip("fnav_data")
from fnav_data import synthetic  # noqa: E402
from fnav_helpers import needs_qwen_tokenizer, qwen_tokenizer_json  # noqa: E402

TOKENIZER = qwen_tokenizer_json()
IMAGE_OPTIONS = dict(min_pixels=32 * 32, max_pixels=64 * 64, vggt_width=56)


def tiny_spatial_encoder():
    torch.manual_seed(0)
    encoder = VGGTSpatialEncoder(VGGTConfig.tiny())
    with torch.no_grad():
        encoder.aggregator.camera_token.normal_()
        encoder.aggregator.register_token.normal_()
    return encoder


def test_streamed_features_equal_encoding_all_frames_at_once():
    encoder = tiny_spatial_encoder()
    frames = torch.rand(1, 6, 3, 28, 42)
    batch = encoder.encode(frames)
    state = None
    for t in range(6):
        streamed, state = encoder.encode_stream(frames[:, t], state, keep=(8, 48))
        torch.testing.assert_close(streamed, batch[:, t], rtol=1e-5, atol=1e-5)


def test_the_spatial_cache_keeps_exactly_the_frames_the_release_keeps():
    """StartRecentKVCache over frames, applied after each frame: the first `start` and the last
    `recent` frames; checked against a reference that keeps one key/value block per frame."""
    encoder = tiny_spatial_encoder()
    start, recent = 2, 3
    frames = torch.rand(1, 9, 3, 28, 42)
    state, reference = None, encoder.aggregator.new_stream()
    for t in range(9):
        ours, state = encoder.encode_stream(frames[:, t], state, keep=(start, recent))
        expected_frames = list(range(t + 1))
        if len(expected_frames) > start + recent:
            expected_frames = expected_frames[:start] + expected_frames[-recent:]
        # The reference: stream with no limit, then cut the cache into per-frame blocks and keep
        # the same frames by list selection.
        theirs = encoder.aggregator.stream(frames[:, t], reference)
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
        per_frame = theirs.shape[1] + encoder.config.patch_start_idx
        kept = list(range(len(reference.frames)))
        if len(kept) > start + recent:
            kept = kept[:start] + kept[-recent:]
        reference.past_kv = [  # blocks after the feature layer never run: no cache
            None if kv is None else tuple(
                torch.cat([x[:, :, k * per_frame:(k + 1) * per_frame] for k in kept], dim=2) for x in kv)
            for kv in reference.past_kv
        ]
        reference.frames = [reference.frames[k] for k in kept]
        assert state.frames == expected_frames == reference.frames, t


@pytest.fixture(scope="module")
def model():
    from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config

    qwen = tiny_qwen3vl_config(vision_depth=1, qwen_vocabulary=True, patch_size=16, max_positions=8192)
    torch.manual_seed(0)
    return FutureNavModel.from_qwen_config(
        qwen, tiny_futurenav_config(fusion_mode="released", answer_end_token_ids=(151645,), merger_hidden_dim=64))


def frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


def make_agent(model, **kw):
    from fnav_train.serve.agent import FutureNavAgent

    return FutureNavAgent(model, str(TOKENIZER), **{**IMAGE_OPTIONS, **kw})


def greedy_without_caches(model, batch, vocabulary, max_new_tokens) -> str:
    """Token by token, the whole sequence again each time (no key/value cache)."""
    from fnav_train.model.batch import locate_sequence_layout

    tokens = []
    ids, mask, mm = batch["input_ids"], batch["attention_mask"], batch["mm_token_type_ids"]
    for _ in range(max_new_tokens):
        layout = locate_sequence_layout(ids, mask, None, mm, batch["image_grid_thw"], model.merge_size)
        with torch.no_grad():
            hidden = model._hidden_states(ids, mask, mm, batch["pixel_values"], batch["image_grid_thw"], None, layout,
                                          spatial_features=batch["spatial_features"])
            logits = model.lm_head(hidden[:, -1:])
        token = int(logits[0, -1].argmax())
        if token in vocabulary.end_token_ids:
            break
        tokens.append(token)
        ids = torch.cat((ids, torch.tensor([[token]])), dim=1)
        mask = torch.cat((mask, torch.ones(1, 1, dtype=mask.dtype)), dim=1)
        mm = torch.cat((mm, torch.zeros(1, 1, dtype=mm.dtype)), dim=1)
    return vocabulary.text_of(tokens)


@needs_qwen_tokenizer
def test_the_agent_shows_the_released_history_and_acts_like_uncached_decoding(model):
    agent = make_agent(model, max_new_tokens=5)
    agent.reset("walk past the sofa and stop at the door", episode_id=7)
    for t, rgb in enumerate(frames(10)):  # t = 9 is the first step past the 8-frame history
        action = agent.act(rgb)
        assert agent.shown_frames() == synthetic.history_indices(t), t
        text = greedy_without_caches(model, agent.prompt(), agent.vocabulary, max_new_tokens=5)
        assert agent.texts[-1] == text and action == parse_action_text(text), t
        assert 0 <= action <= 3


@needs_qwen_tokenizer
def test_the_agent_fuses_the_streamed_current_frame(model):
    """Released fusion at evaluation: the features the spatial encoder streamed for the current
    frame, with the cache of the episode's earlier frames."""
    agent = make_agent(model)
    agent.reset("go left")
    shots = frames(3, seed=1)
    for rgb in shots:
        agent.act(rgb)
    import io

    from PIL import Image

    from fnav_data.pixels import process_images

    vggt = []
    for rgb in shots:
        png = io.BytesIO()
        Image.fromarray(rgb).save(png, "PNG")
        vggt.append(process_images([png.getvalue()], qwen=False, vggt=True, vggt_width=56,
                                   return_tensors="pt")["images_vggt"][0])
    encoded = model.vggt.encode(torch.stack(vggt)[None])  # all frames at once, causal
    streamed = agent.prompt()["spatial_features"][0, -1].flatten(0, 1)
    torch.testing.assert_close(streamed, encoded[0, -1], rtol=1e-5, atol=1e-5)


@needs_qwen_tokenizer
def test_the_agent_stops_at_the_step_limit_and_refuses_bad_input(model):
    agent = make_agent(model, max_steps=2)
    with pytest.raises(RuntimeError, match="reset"):
        agent.act(frames(1)[0])
    agent.reset("stop here")
    for rgb in frames(2):
        agent.act(rgb)
    assert agent.act(frames(1)[0]) == STOP and agent.step == 3
    with pytest.raises(ValueError, match="uint8"):
        agent.act(np.zeros((48, 64, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="empty"):
        agent.reset("  ")


def test_the_agent_runs_closed_loop_through_an_environment(model, tmp_path):
    """The agent and the closed-loop runner fit together: a tiny random model driven through a
    straight corridor, with the step limit as the release's, scored and summarised."""
    from fnav_train.actions import MOVE_FORWARD
    from fnav_train.evaluate.closed_loop import NavigationEpisode, evaluate_closed_loop

    class Corridor:
        def episodes(self):
            return [NavigationEpisode(k, f"walk ahead {k} metres", [0, 0, 0], [0, 0, -k], [[0, 0, 0], [0, 0, -k]], k)
                    for k in (1, 2)]

        def reset(self, episode):
            self.z, self.t = 0.0, 0
            return frames(1, seed=0)[0]

        def step(self, action):
            self.t += 1
            self.z -= 0.25 if action == MOVE_FORWARD else 0.0
            return frames(1, seed=self.t)[0], False

        def position(self):
            return np.array([0.0, 0.0, self.z])

        def geodesic(self, a, b):
            return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))

    agent = make_agent(model, max_steps=3)
    summary = evaluate_closed_loop(agent, Corridor(), tmp_path, max_steps=10)
    assert summary["episodes"] == 2
    for k in (1, 2):
        record = json.loads((tmp_path / f"{k}.json").read_text())
        # The agent says STOP at its step limit (4th action) if it has not before.
        assert 1 <= record["metrics"]["steps_taken"] <= 4 and record["actions"][-1] in ACTION_NAMES


@needs_qwen_tokenizer
@pytest.mark.parametrize("fusion, context", [("released", "stream"), ("per_frame", "frame"), ("per_frame", "stream")])
def test_a_long_episode_keeps_a_bounded_number_of_encoded_frames_and_acts_the_same(model, fusion, context):
    """A robot's episode: past the bound, frames keep only their bytes; a frame shown again is
    encoded again from them, and every answer is the unbounded agent's. Streamed per-frame
    features cannot be made again: they are kept while a later prompt can show their frame."""
    import io

    from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config

    if (fusion, context) != ("released", "stream"):
        qwen = tiny_qwen3vl_config(vision_depth=1, qwen_vocabulary=True, patch_size=16, max_positions=8192)
        torch.manual_seed(0)
        model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config(
            fusion_mode=fusion, spatial_context=context, answer_end_token_ids=(151645,), merger_hidden_dim=64))

    from PIL import Image

    from fnav_data.pixels import decode_rgb

    shots = []
    for rgb in frames(30, seed=5):
        jpeg = io.BytesIO()
        Image.fromarray(rgb).save(jpeg, "JPEG", quality=90)
        shots.append(jpeg.getvalue())
    unbounded, bounded = make_agent(model, max_new_tokens=5), make_agent(model, max_new_tokens=5, max_encoded_frames=9)
    for agent in (unbounded, bounded):
        agent.reset("walk past the sofa and stop at the door", episode_id=3)
    sizes = []
    for jpeg in shots:
        rgb = decode_rgb(jpeg)
        assert unbounded.act(rgb) == bounded.act(rgb, encoded=jpeg)
        episode = bounded._require()
        assert sum(frame.image is not None for frame in episode.frames) <= 9
        spatial_kept = [k for k, frame in enumerate(episode.frames) if frame.spatial is not None]
        if fusion == "released":
            assert spatial_kept == [episode.step - 1]  # the released fusion reads the newest frame's alone
        elif context == "frame":
            assert spatial_kept == [k for k, frame in enumerate(episode.frames) if frame.image is not None]
        else:  # the history rule never shows 0 < j < step // 8 again
            assert spatial_kept == [0, *range(max(1, episode.step // 8 - 1), episode.step)]
        assert episode.frames[-1].png == jpeg  # the robot's bytes, not a PNG made again
        sizes.append(bounded.kept_bytes())
    assert bounded.texts == unbounded.texts and any(bounded.texts)
    # From the bound on, a step adds the frame's JPEG and its grid (3 int64), nothing that grows.
    growth = [after - before - len(jpeg) for before, after, jpeg in zip(sizes[9:], sizes[10:], shots[10:])]
    if context == "frame" or fusion == "released":
        assert max(growth) <= 3 * 8, growth
        assert unbounded.kept_bytes() > 2 * bounded.kept_bytes()
    with pytest.raises(ValueError, match="max_history"):
        make_agent(model, max_encoded_frames=4)
