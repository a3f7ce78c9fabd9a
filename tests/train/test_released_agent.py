"""Agent parity: fnav's ``FutureNavAgent`` against the released evaluation agent itself
(``eval/agent.py``, ``FutureNav_R2R_Agent``, run by ``released/agent_episodes.py`` on the released
stack) on the same weights, instruction and frames.

Three episodes of the built-in world (58, 77 and 83 steps, so the released spatial cache of the
first 8 + last 48 frames trims in each), replayed along the expert's actions so that both agents
see the same frames whatever they decide; the real Qwen3 tokenizer and the processor files of a
Qwen3-VL checkpoint, written offline. At every step the prompt token ids, the Qwen pixels and
grids, the VGGT images, the streamed spatial features of the current frame, the frames the cache
holds, the prefill's logits, the decoded text and the parsed action equal the release's.

The model is random but made decisive: the language-model head's rows of the action-text tokens
(and ``<|im_end|>``, ``<|endoftext|>``) are scaled up along the directions in which the agent's
prefill hidden state varies over the first episode's full-history steps, so greedy decoding emits
action text whose choice follows the frames (measured: STOP 16, MOVE_FORWARD 142, TURN_LEFT 60
over the 218 steps, 86 distinct texts; the test asserts at least 3 actions and 10 texts). Every weight is a
bfloat16 value, because the released agent loads in bfloat16; both sides compute in float32.

The fnav agent corresponds to the released one with a released checkpoint's settings:
``fusion_mode="released"``, ``spatial_context="stream"``, the spatial cache (8, 48), history 8,
``qwen_source="vggt"``, and the released agent's pixel limits ``min_pixels=784``,
``max_pixels=1605632``, which are not fnav's defaults (Qwen3-VL's 65536 / 16777216): shown by
``test_the_released_pixel_limits_are_an_option_not_the_default``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fnav_helpers import needs_qwen_tokenizer, qwen_tokenizer_json
from released_stack import needs_release, released_python

pytest.importorskip("fnav_data")
from fnav_data.world import WorldEnvironment, WorldOptions, synth_world  # noqa: E402

pytestmark = [needs_release, needs_qwen_tokenizer]

WORLD = WorldOptions(seed=0, train_houses=1, unseen_houses=1, episodes={"train": 0, "val_seen": 0, "val_unseen": 3},
                     rooms=(2, 4), width=64, height=12, path_m=(9.0, 11.0), streamvln=False)
#: eval/agent.py's module constants, which its AutoProcessor takes.
RELEASED_PIXELS = dict(min_pixels=28 * 28, max_pixels=1605632)
#: The released cache: StartRecentKVCache(start_size=8, recent_size=48).
CACHE_START, CACHE_RECENT = 8, 48
#: Action-text tokens whose head rows are made decisive.
DECISIVE_TEXTS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "<|im_end|>", "<|endoftext|>")
# Tolerances. Pixels: fnav's native resize against the fast processor's float interpolate (the
# 644 -> 640 columns resample; tests/test_pixels.py bounds the same path at 2e-4). Features and
# logits: the same float32 arithmetic in another order (ours skips the blocks after the feature
# layer, batches the heads differently; ~1e-6 measured), over 80 streamed frames.
PIXEL_TOL = 2e-4
FEATURE_TOL = dict(rtol=1e-4, atol=1e-4)
LOGIT_TOL = dict(rtol=1e-4, atol=1e-4)

# The Qwen3-VL processor and tokenizer files of a checkpoint directory, as Qwen3-VL-4B-Instruct
# ships them (the values the released agent's AutoProcessor / AutoTokenizer read).
PREPROCESSOR = {"image_processor_type": "Qwen2VLImageProcessorFast", "processor_class": "Qwen3VLProcessor",
                "patch_size": 16, "temporal_patch_size": 2, "merge_size": 2, "image_mean": [0.5] * 3,
                "image_std": [0.5] * 3, "size": {"shortest_edge": 65536, "longest_edge": 16777216}}
VIDEO_PREPROCESSOR = {**PREPROCESSOR, "video_processor_type": "Qwen3VLVideoProcessor", "fps": 2,
                      "size": {"shortest_edge": 4096, "longest_edge": 25165824}}
del VIDEO_PREPROCESSOR["image_processor_type"]
TOKENIZER_CONFIG = {"tokenizer_class": "Qwen2Tokenizer", "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>",
                    "model_max_length": 262144, "clean_up_tokenization_spaces": False, "add_prefix_space": False}


def spatial_config():
    from fnav_train.model.spatial.config import VGGTConfig

    # VGGT-1B's structure (DINOv2 with 4 registers, 2D RoPE, 518 position grid) at ViT-S width, 2
    # aggregator layers, 1 DINOv2 block: the released side builds the same (released/agent_episodes.py).
    return VGGTConfig(img_size=518, embed_dim=384, depth=2, num_heads=6, num_register_tokens=4, backbone_depth=1,
                      backbone_num_heads=6)


def world_episodes(root: Path) -> list[dict]:
    """Each val_unseen episode's frames along its expert actions, written for both sides."""
    synth_world(root / "world", WORLD, workers=1, progress=False)
    env = WorldEnvironment(root / "world", "val_unseen")
    episodes = []
    for episode in env.episodes():
        frames = [env.reset(episode)]
        for action in episode.expert_actions[:-1]:  # the last (STOP) shows no new frame
            frames.append(env.step(action)[0])
        name = f"frames-{episode.episode_id}.npy"
        np.save(root / name, np.stack(frames))
        episodes.append(dict(episode_id=episode.episode_id, instruction=episode.instruction, frames=name))
    (root / "episodes.json").write_text(json.dumps(episodes))
    return episodes


def random_model():
    from fnav_train import FutureNavModel
    from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config

    qwen = tiny_qwen3vl_config(vision_depth=1, qwen_vocabulary=True, patch_size=16, max_positions=8192)
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config(
        fusion_mode="released", spatial=spatial_config(), answer_end_token_ids=(151645,), merger_hidden_dim=64))
    with torch.no_grad():
        for parameter in model.parameters():  # bfloat16 values: the released agent loads in bfloat16
            parameter.copy_(parameter.bfloat16().float())
    return model.eval()


def make_agent(model, **options):
    from fnav_train.serve.agent import FutureNavAgent

    return FutureNavAgent(model, str(qwen_tokenizer_json()), **{**RELEASED_PIXELS, **options})


def make_decisive(model, frames: np.ndarray, instruction: str) -> list[int]:
    """Scales the head rows of the action-text tokens along the directions in which the prefill's
    last hidden state varies over ``frames`` (centred, and orthogonal to its mean), so that they
    outrank every other token and their order follows the frames. Returns the token ids."""
    import tokenizers

    tokenizer = tokenizers.Tokenizer.from_file(str(qwen_tokenizer_json()))
    ids = sorted({i for text in DECISIVE_TEXTS for i in tokenizer.encode(text, add_special_tokens=False).ids})
    hidden = []
    hook = model.lm_head.register_forward_hook(  # the prefill's call is the 2-D one
        lambda module, args, out: hidden.append(args[0]) if args[0].ndim == 2 else None)
    agent = make_agent(model, max_new_tokens=1)
    agent.reset(instruction)
    for rgb in frames:
        agent.act(rgb)
    hook.remove()
    hidden = torch.cat(hidden[CACHE_START + 1:])  # steps with a full history: what varies is the frames
    with torch.no_grad():
        mean = hidden.mean(0)
        _, _, directions = torch.linalg.svd(hidden - mean, full_matrices=False)
        generator = torch.Generator().manual_seed(1)
        rows = torch.randn(len(ids), 8, generator=generator) @ directions[:8]
        unit = mean / mean.norm()
        rows -= (rows @ unit)[:, None] * unit
        others = (hidden @ model.lm_head.weight.T).abs().max()
        rows *= 5 * others / ((hidden - mean) @ rows.T).std()
        model.lm_head.weight[ids] = rows.bfloat16().float()
    return ids


def write_checkpoint(model, root: Path) -> tuple[Path, Path]:
    """fnav's export with the processor files, and the copy the released code loads (see below)."""
    from safetensors.torch import load_file, save_file

    from fnav_train.model.export import export_released
    from test_text import QWEN3_VL_TEMPLATE

    assets = root / "assets"
    assets.mkdir()
    shutil.copyfile(qwen_tokenizer_json(), assets / "tokenizer.json")
    (assets / "tokenizer_config.json").write_text(json.dumps({**TOKENIZER_CONFIG, "chat_template": QWEN3_VL_TEMPLATE}))
    (assets / "chat_template.json").write_text(json.dumps({"chat_template": QWEN3_VL_TEMPLATE}))
    (assets / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR))
    (assets / "video_preprocessor_config.json").write_text(json.dumps(VIDEO_PREPROCESSOR))
    export = root / "export"
    export_released(model, export, assets_from=assets)
    # The released copy: transformers 4.57 reads the rotary settings as rope_scaling + rope_theta
    # (5.x writes rope_parameters; issue 36 item 4), and its heads are sized for VGGT-1B's 2048
    # features (hard-coded) where ours follow the reduced encoder: they never run in the agent,
    # so they are left out and the released loader initialises its own.
    released = root / "released-checkpoint"
    shutil.copytree(export, released)
    config = json.loads((released / "config.json").read_text())
    for section in (config, config["text_config"]):
        rope = section.get("rope_parameters")
        if rope is not None and "rope_scaling" not in section:
            section["rope_scaling"] = {key: value for key, value in rope.items() if key != "rope_theta"}
            section["rope_theta"] = rope["rope_theta"]
    (released / "config.json").write_text(json.dumps(config))
    weights = load_file(released / "model.safetensors")
    sized_by_vggt_1b = ("forward_head.", "gen_head.", "inverse_next_proj.")
    save_file({k: v for k, v in weights.items() if not k.startswith(sized_by_vggt_1b)}, released / "model.safetensors",
              metadata={"format": "pt"})
    return export, released


def run_fnav_agent(export: Path, root: Path, episodes: list[dict]) -> dict:
    """fnav's agent on the exported model, recording per step what the released side records."""
    from fnav_train.model.export import load_exported

    model, _ = load_exported(export, dtype=torch.float32)
    model.eval()
    agent = make_agent(model)
    step: dict = {}
    encode_streams = model.vggt.encode_streams

    def recording_encode_streams(frames, states, keep=None):
        step["images_vggt"] = frames.clone()
        return encode_streams(frames, states, keep=keep)

    model.vggt.encode_streams = recording_encode_streams

    def after_head(module, args, out):  # the prefill's call is the 2-D one (decoding passes [B, 1, H])
        if args[0].ndim == 2:
            step["logits"] = out[0].float().clone()

    model.lm_head.register_forward_hook(after_head)
    records = {}
    for episode in episodes:
        record = {key: [] for key in ("input_ids", "pixel_values", "image_grid_thw", "images_vggt", "spatial",
                                      "cached_frames", "logits", "actions")}
        agent.reset(episode["instruction"], episode_id=episode["episode_id"])
        for rgb in np.load(root / episode["frames"]):
            step.clear()
            record["actions"].append(agent.act(rgb))
            prompt = agent.prompt()
            record["input_ids"].append(prompt["input_ids"][0])
            record["pixel_values"].append(prompt["pixel_values"])
            record["image_grid_thw"].append(prompt["image_grid_thw"])
            record["images_vggt"].append(step["images_vggt"])
            record["spatial"].append(prompt["spatial_features"][0, -1].reshape(-1, model.vggt.feature_dim))
            record["cached_frames"].append(list(agent._episode.stream.frames))
            record["logits"].append(step["logits"])
        record["texts"] = agent.texts
        records[episode["episode_id"]] = record
    return records


@pytest.fixture(scope="module")
def both_agents(tmp_path_factory):
    root = tmp_path_factory.mktemp("released-agent")
    episodes = world_episodes(root)
    model = random_model()
    first = episodes[0]
    make_decisive(model, np.load(root / first["frames"]), first["instruction"])
    export, released_checkpoint = write_checkpoint(model, root)
    (root / "spatial.json").write_text(json.dumps(dataclasses.asdict(spatial_config())))
    (root / "released").mkdir()
    released_python("agent_episodes.py", released_checkpoint, root / "episodes.json", root / "spatial.json",
                    root / "released", timeout=1800)
    theirs = {e["episode_id"]: torch.load(root / "released" / f"{e['episode_id']}.pt") for e in episodes}
    ours = run_fnav_agent(export, root, episodes)
    return episodes, ours, theirs


def test_the_episodes_are_long_enough_for_the_cache_to_trim(both_agents):
    episodes, ours, theirs = both_agents
    assert len(episodes) == 3
    for episode in episodes:
        steps = len(theirs[episode["episode_id"]]["actions"])
        assert steps > CACHE_START + CACHE_RECENT, (episode["episode_id"], steps)


def test_prompts_equal_the_released_agents_at_every_step(both_agents):
    episodes, ours, theirs = both_agents
    for episode in episodes:
        mine, release = ours[episode["episode_id"]], theirs[episode["episode_id"]]
        assert len(mine["input_ids"]) == len(release["input_ids"])
        for t in range(len(release["input_ids"])):
            where = f"episode {episode['episode_id']} step {t}"
            assert torch.equal(mine["input_ids"][t], release["input_ids"][t]), where
            assert torch.equal(mine["image_grid_thw"][t], release["image_grid_thw"][t]), where
            assert mine["pixel_values"][t].shape == release["pixel_values"][t].shape, where
            assert (mine["pixel_values"][t] - release["pixel_values"][t]).abs().max() < PIXEL_TOL, where
            # The released agent gives its model the current frame's VGGT image alone.
            assert len(release["images_vggt"][t]) == 1 and release["images_vggt"][t][0].shape[0] == 1, where
            assert torch.equal(mine["images_vggt"][t], release["images_vggt"][t][0]), where


def test_streamed_features_and_the_trimmed_cache_equal_the_releases(both_agents):
    """The current frame's features are streamed after the frames the cache kept: equal features
    past step 56 need the same kept frames (the first 8 and the last 48)."""
    episodes, ours, theirs = both_agents
    for episode in episodes:
        mine, release = ours[episode["episode_id"]], theirs[episode["episode_id"]]
        for t, (kept, count) in enumerate(zip(mine["cached_frames"], release["cached_frames"])):
            expected = list(range(t + 1))
            if len(expected) > CACHE_START + CACHE_RECENT:
                expected = expected[:CACHE_START] + expected[-CACHE_RECENT:]
            assert kept == expected and count == len(expected), (episode["episode_id"], t)
            torch.testing.assert_close(mine["spatial"][t], release["spatial"][t], **FEATURE_TOL)


def test_actions_and_texts_equal_the_releases_and_vary(both_agents):
    episodes, ours, theirs = both_agents
    actions, texts = [], set()
    for episode in episodes:
        mine, release = ours[episode["episode_id"]], theirs[episode["episode_id"]]
        for t in range(len(release["logits"])):
            torch.testing.assert_close(mine["logits"][t], release["logits"][t], **LOGIT_TOL)
        assert mine["texts"] == release["texts"], episode["episode_id"]
        assert mine["actions"] == release["actions"], episode["episode_id"]
        actions += release["actions"]
        texts |= set(release["texts"])
    counts = np.bincount(actions, minlength=4)
    print(f"actions over {len(actions)} steps (STOP, FORWARD, LEFT, RIGHT): {counts.tolist()}; "
          f"{len(texts)} distinct texts")
    assert (counts > 0).sum() >= 3 and len(texts) >= 10, counts


def test_the_released_pixel_limits_are_an_option_not_the_default(both_agents):
    """The released agent's processor limits (784..1605632 pixels) against fnav's defaults
    (Qwen3-VL's preprocessor_config, 65536..16777216): they differ only for frames under 65536
    pixels after the VGGT crop, as these 64x12 renders (126x644 for VGGT, cropped to 110x644: a
    96x640 Qwen image, which fnav's default lifts to 128x640). Habitat's 640x480 gives 480x640 either way."""
    from fnav_data.pixels import process_images

    episodes, ours, theirs = both_agents
    release_grid = theirs[episodes[0]["episode_id"]]["image_grid_thw"][0]
    png = _png(np.zeros((WORLD.height, WORLD.width, 3), np.uint8))
    default = process_images([png], vggt=False, qwen_source="vggt", return_tensors="pt")["image_grid_thw"]
    released = process_images([png], vggt=False, qwen_source="vggt", return_tensors="pt",
                              **RELEASED_PIXELS)["image_grid_thw"]
    assert release_grid.tolist() == released.tolist() == [[1, 6, 40]]
    assert default.tolist() == [[1, 8, 40]]


def _png(rgb: np.ndarray) -> bytes:
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(rgb).save(out, "PNG")
    return out.getvalue()
