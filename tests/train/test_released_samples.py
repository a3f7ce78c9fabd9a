"""Sample parity with the released FutureNav (issue 36, item 2): the released sample builder
(``src/qwen_vl/data/data_qwen_obshead.py`` over ``data_qwen.py`` and ``rope2d.py``, run by
``released/released_samples.py`` on its own stack) and fnav's shards + training loader
(``fnav-data build-shards`` on the chat source, then ``fnav_train.train.data.training_dataset`` with
the 4B recipe's data settings) on one released-format chat JSON file.

Compared per sample (matched by the record's id): the bytes of every frame shown (the history
selection), input ids, labels, image grids, the M-RoPE position ids each side feeds the model
(``rope2d.get_rope_index_25`` against ``FutureNavModel.position_ids``), the VGGT images, the Qwen
pixels, the action and previous-action labels and the next frame (its file and its VGGT image),
for a short episode (6 frames) and a long one (14: the linspace history from step 9 on).

What reproduces the release is three switches (``RELEASED_TRAINING``); fnav's defaults depart
from it on purpose, and ``test_fnav_defaults_depart_only_where_documented`` shows each
departure's two values:
- ``data.system_prompt``: the released trainer's system turn is Qwen2-VL's "You are a helpful
  assistant." (its ``preprocess_qwen_2_visual``), while its agent evaluates with the VLN system
  prompt; fnav trains with the evaluation prompt by default.
- ``data.label_newline``: the released trainer labels its whole assistant turn after
  ``<|im_start|>assistant\\n``, the ``\\n`` after ``<|im_end|>`` included.
- ``data.qwen_source: vggt``: the released Qwen pixels are resampled from the 644-wide VGGT image,
  fnav's default from the frame itself.

Pixels. PNG frames make the decoders agree, so what remains is the resampling: the VGGT images
and the VGGT crop the release hands its Qwen processor are equal to fnav's bit for bit. The Qwen
processor itself is transformers' slow ``Qwen2VLImageProcessor`` here (the fast one, which the
release gets where torchvision is installed, cannot run without torchvision): it turns the float
crop into 8 bits, truncating, before its Pillow resample, where the fast one and fnav resample in
float. Measured on these frames: at most 1.6 levels of 1/127.5 (0.0126), 0.29 on average;
against the fast processor's operation on the same released crop (float antialiased bicubic),
fnav is within 2e-4. JPEG frames add the decoders' difference (zune-jpeg against libjpeg-turbo:
``test_jpeg_frames_differ_by_the_decoders_alone``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from fnav_helpers import chat_spec, needs_qwen_tokenizer, qwen_tokenizer_json
from released_stack import needs_release, released_python

import fnav_data
from fnav_data import synthetic
from fnav_data.features.cache import _vggt_input
from fnav_data.text import DEFAULT_SYSTEM_PROMPT, IGNORE_INDEX

pytestmark = [needs_release, needs_qwen_tokenizer]

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "src-train" / "configs" / "futurenav-4b-0k.yaml"
#: The released trainer's system turn (Qwen2-VL's default, hard-coded in preprocess_qwen_2_visual).
RELEASED_SYSTEM_PROMPT = "You are a helpful assistant."
#: The switches with which fnav's loader gives the released samples.
RELEASED_TRAINING = [f"data.system_prompt='{RELEASED_SYSTEM_PROMPT}'", "data.label_newline=true",
                     "data.qwen_source=vggt"]
#: One level of Qwen's normalised pixels ((x / 255 - 0.5) / 0.5).
QWEN_LEVEL = 2 / 255
#: The seed whose two chat episodes have 14 and 6 frames.
SEED = 1
#: The short episode's instruction gets an inner newline and outer spaces: the released trainer
#: feeds the stored prompt verbatim, so fnav's must hold the whole instruction, as written.
EDITED_INSTRUCTION = " {instruction}\nThen wait by the door. "

# Qwen3-VL-4B-Instruct's preprocessor_config.json (the values; no weights are involved).
QWEN3_VL_PREPROCESSOR = {
    "size": {"longest_edge": 16777216, "shortest_edge": 65536}, "patch_size": 16, "temporal_patch_size": 2,
    "merge_size": 2, "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
    "processor_class": "Qwen3VLProcessor", "image_processor_type": "Qwen2VLImageProcessorFast",
}


def processor_directory(path: Path) -> Path:
    """A Qwen3-VL processor directory built offline: the shipped Qwen3 tokenizer files (the
    released trainer loads the slow tokenizer, which reads vocab.json and merges.txt) and
    Qwen3-VL's image-processor settings."""
    path.mkdir(parents=True, exist_ok=True)
    shipped = qwen_tokenizer_json().parent
    for name in ("tokenizer.json", "tokenizer_config.json", "vocab.json", "merges.txt"):
        shutil.copyfile(shipped / name, path / name)
    (path / "preprocessor_config.json").write_text(json.dumps(QWEN3_VL_PREPROCESSOR, indent=1))
    return path


def write_chat_source(root: Path, *, image_format: str, id_style: str = "steps", n_episodes: int = 2,
                      episode_len=(5, 14)) -> synthetic.ChatFixture:
    """The chat JSON fixture (640x480 frames), the last episode's instruction edited (see
    ``EDITED_INSTRUCTION``) in every one of its records."""
    fx = synthetic.write_chat(root, n_episodes=n_episodes, size=(640, 480), seed=SEED, episode_len=episode_len,
                              image_format=image_format, id_style=id_style)
    name = list(fx.episodes)[-1]
    old = fx.instructions[name]
    new = EDITED_INSTRUCTION.format(instruction=old)
    records = json.loads(Path(fx.path).read_text())
    for record in records:
        if record["id"].startswith(f"{name}/"):
            human = record["conversations"][0]
            human["value"] = human["value"].replace(f"Your task is to {old} ", f"Your task is to {new} ")
    Path(fx.path).write_text(json.dumps(records, indent=1))
    fx.instructions[name] = new
    return fx


class Sides:
    """One chat file through both builders: the released samples (by id) and fnav's dataset."""

    def __init__(self, root: Path, fx: synthetic.ChatFixture):
        self.fx = fx
        self.shards = root / "shards"
        fnav_data.build_shards([chat_spec(fx)], self.shards)
        self.released_dir = root / "released"
        released_python("released_samples.py", fx.path, Path(fx.path).parent, processor_directory(root / "processor"),
                        self.released_dir)
        self.summary = json.loads((self.released_dir / "index.json").read_text())
        self.released = {e["id"]: torch.load(self.released_dir / e["file"]) for e in self.summary["samples"]}
        self.frames = torch.load(self.released_dir / "frames.pt")
        self.pair = torch.load(self.released_dir / "batch-pair.pt")

    def dataset(self, *overrides: str):
        from fnav_train.run.loading import load_run_config
        from fnav_train.run.resolved import resolve_run
        from fnav_train.train.data import training_dataset

        config = load_run_config(RECIPE, [f"data.datasets=[{self.shards}]", "data.features=null",
                                          "data.pixel_dtype=float32", *overrides])
        run = resolve_run(config, None, tokenizer_file=str(qwen_tokenizer_json()))
        data = training_dataset(run, str(self.shards), shared_slots=0)
        data.by_id = {data.data.sample(i, frames=False)["id"]: i for i in range(len(data))}
        return data


@pytest.fixture(scope="module")
def png(tmp_path_factory) -> Sides:
    root = tmp_path_factory.mktemp("released-samples-png")
    sides = Sides(root, write_chat_source(root / "chat", image_format="png"))
    assert sorted(len(a) for a in sides.fx.episodes.values()) == [6, 14]  # a short and a long episode
    return sides


@pytest.fixture(scope="module")
def position_model():
    """A tiny FutureNavModel, for the position ids fnav computes and feeds its language model
    (they depend on the tokens and grids alone, not on the widths)."""
    from fnav_train import FutureNavModel
    from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config

    return FutureNavModel.from_qwen_config(tiny_qwen3vl_config(), tiny_futurenav_config())


def fnav_positions(model, batch) -> torch.Tensor:
    return model.position_ids(batch["input_ids"], batch["mm_token_type_ids"], batch["image_grid_thw"],
                              batch["attention_mask"])


def split_per_image(pixel_values: torch.Tensor, grids: torch.Tensor) -> list[torch.Tensor]:
    return list(torch.split(pixel_values, grids.prod(1).tolist()))


def test_samples_equal_the_released_builder_with_the_release_switches(png, position_model):
    data = png.dataset(*RELEASED_TRAINING)
    assert len(data) == len(png.released) == 20
    assert png.summary["image_processor"] == "Qwen2VLImageProcessor" and png.summary["tokenizer"] == "Qwen2Tokenizer"
    qwen_errors, spread, stops = [], 0, 0
    for sample_id, released in png.released.items():
        index = data.by_id[sample_id]
        sample = data.data.sample(index)
        batch = data[index]
        # History: the frames fnav decodes are the files the released builder opened, in order.
        assert sample["frames"] == [Path(p).read_bytes() for p in released["images"]], sample_id
        spread += sample["frame_ids"] != list(range(sample["frame_ids"][0], sample["frame_ids"][-1] + 1))
        # Text.
        assert torch.equal(batch["input_ids"][0], released["input_ids"]), sample_id
        assert torch.equal(batch["labels"][0], released["labels"]), sample_id
        assert torch.equal(batch["image_grid_thw"], released["image_grid_thw"]), sample_id
        assert torch.equal(fnav_positions(position_model, batch), released["position_ids"]), sample_id
        # Targets of the world-model heads.
        assert batch["action_labels"].item() == released["action_label"], sample_id
        assert batch["prev_action_labels"].item() == released["prev_action_label"], sample_id
        next_id = sample["next_frame_id"]
        assert next_id is not None and released["next_image"] is not None
        assert data.data.frame(next_id) == Path(released["next_image"]).read_bytes(), sample_id
        stops += next_id == sample["frame_ids"][-1]  # STOP: the next frame is the current one
        next_vggt = png.frames[released["next_image"]]["next_frame_vggt_img"]
        assert torch.equal(torch.from_numpy(_vggt_input(data.data, next_id, 644)), next_vggt), sample_id
        # Pixels, image by image (the released builder processes each on its own).
        made = [png.frames[p] for p in released["images"]]
        assert torch.equal(batch["images_vggt"][0], torch.stack([m["images_vggt"] for m in made])), sample_id
        for ours, theirs in zip(split_per_image(batch["pixel_values"], batch["image_grid_thw"]), made):
            assert theirs["qwen_input"].shape == (3, 490, 644)
            assert torch.equal(theirs["qwen_input"], theirs["images_vggt"])  # the crop is the whole VGGT image
            qwen_errors.append((ours - theirs["pixel_values"]).abs())
    assert spread == 5 and stops == 2  # the long episode's steps 9..13; each episode's last step
    errors = torch.cat([e.flatten() for e in qwen_errors]) / QWEN_LEVEL
    # Measured: max 1.61 levels, mean 0.29 (the slow processor's 8-bit truncation; module doc).
    assert errors.max() <= 2.0 and errors.mean() <= 0.4


def test_the_stored_human_turn_gives_the_released_prompt_too(png):
    """``data.use_human_text``: the prompt from each record's stored human turn, as the released
    builder reads it (the newline after each ``<image>`` dropped)."""
    data = png.dataset(*RELEASED_TRAINING, "data.use_human_text=true")
    for sample_id, released in png.released.items():
        batch = data[data.by_id[sample_id]]
        assert torch.equal(batch["input_ids"][0], released["input_ids"]), sample_id
        assert torch.equal(batch["labels"][0], released["labels"]), sample_id


def test_qwen_pixels_equal_the_fast_processors_resample_of_the_released_crop(png):
    """The operation of transformers' fast processor (float, antialiased bicubic, then (x - 0.5)
    / 0.5 and Qwen's patch order) on the crop the release handed its processor: fnav's pixels."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    data = png.dataset(*RELEASED_TRAINING)
    patchify = Qwen2VLImageProcessorPil(patch_size=16, temporal_patch_size=2, merge_size=2).patchify
    released = png.released[next(i for i, r in png.released.items() if len(r["images"]) == 9)]
    batch = data[data.by_id[released["id"]]]
    for ours, path in zip(split_per_image(batch["pixel_values"], batch["image_grid_thw"]), released["images"]):
        crop = png.frames[path]["qwen_input"]
        resized = torch.nn.functional.interpolate(crop[None], size=(480, 640), mode="bicubic", antialias=True,
                                                  align_corners=False)[0]
        rows, _, _ = patchify(((resized - 0.5) / 0.5).numpy(), 16, 2, 2)
        assert np.abs(ours.numpy() - rows).max() < 2e-4


def test_batches_of_two_equal_the_released_collator(png, position_model):
    data = png.dataset(*RELEASED_TRAINING)
    batch = data.__getitems__([data.by_id[i] for i in png.pair["ids"]])
    for key in ("input_ids", "labels", "attention_mask", "image_grid_thw"):
        assert torch.equal(batch[key].to(png.pair[key].dtype), png.pair[key]), key
    ours, theirs = fnav_positions(position_model, batch), png.pair["position_ids"]
    real = batch["attention_mask"].bool()[None].expand_as(ours)
    assert torch.equal(ours[real], theirs[real])
    # Padding: the released collator pads position ids with 1, fnav's with 0; masked either way.
    assert not real.all() and (theirs[~real] == 1).all() and (ours[~real] == 0).all()


def test_fnav_defaults_depart_only_where_documented(png):
    """fnav's defaults (the recipe's settings with the library's Qwen pixel source, ``frame``; the
    GPU recipes set ``vggt``): the same images and frames, and the three departures of the module
    doc, each shown with both values."""
    default = png.dataset("data.qwen_source=frame")
    assert default.chat.system_prompt == DEFAULT_SYSTEM_PROMPT
    system_turn = len(default.chat.tokenizer.encode(f"<|im_start|>system\n{DEFAULT_SYSTEM_PROMPT}<|im_end|>\n").ids)
    released_turn = len(default.chat.tokenizer.encode(f"<|im_start|>system\n{RELEASED_SYSTEM_PROMPT}<|im_end|>\n").ids)
    frame_errors = []
    for sample_id, released in list(png.released.items())[:4]:
        batch = default[default.by_id[sample_id]]
        ids, labels = batch["input_ids"][0], batch["labels"][0]
        # System turn: only it differs.
        assert not torch.equal(ids, released["input_ids"])
        assert torch.equal(ids[system_turn:], released["input_ids"][released_turn:])
        # Labels: the released ones add the "\n" after <|im_end|>, the last token.
        theirs = released["labels"][released_turn:].clone()
        assert theirs[-1] != IGNORE_INDEX and labels[-1] == IGNORE_INDEX
        theirs[-1] = IGNORE_INDEX
        assert torch.equal(labels[system_turn:], theirs)
        # Qwen pixels from the frame (no resample for 640x480) against the release's from the VGGT image.
        assert torch.equal(batch["image_grid_thw"], released["image_grid_thw"])
        for ours, path in zip(split_per_image(batch["pixel_values"], batch["image_grid_thw"]), released["images"]):
            frame_errors.append((ours - png.frames[path]["pixel_values"]).abs().max() / QWEN_LEVEL)
    # Measured: up to 13 levels, 1.1 on average over all samples (two resamples against none),
    # where qwen_source=vggt stays within 1.6.
    assert max(frame_errors) > 5


def test_the_instruction_is_kept_whole(png):
    """The edited instruction (inner newline, outer spaces) reaches fnav's prompt as written."""
    data = png.dataset(*RELEASED_TRAINING)
    instructions = {data.data.episode(e)["instruction"] for e in range(data.data.num_episodes)}
    assert instructions == set(png.fx.instructions.values())
    assert any("\nThen wait by the door. " in text for text in instructions)


@pytest.fixture(scope="module")
def jpeg(tmp_path_factory) -> Sides:
    root = tmp_path_factory.mktemp("released-samples-jpeg")
    return Sides(root, write_chat_source(root / "chat", image_format="jpeg", id_style="numbered", n_episodes=1,
                                         episode_len=(6, 6)))


def test_jpeg_frames_differ_by_the_decoders_alone(jpeg):
    """Quality-90 JPEG: fnav decodes with zune-jpeg, the release with Pillow's libjpeg-turbo;
    the rest of both paths is the PNG test's."""
    data = jpeg.dataset(*RELEASED_TRAINING)
    vggt, qwen = [], []
    for sample_id, released in jpeg.released.items():
        batch = data[data.by_id[sample_id]]
        assert torch.equal(batch["input_ids"][0], released["input_ids"])
        made = [jpeg.frames[p] for p in released["images"]]
        vggt.append((batch["images_vggt"][0] - torch.stack([m["images_vggt"] for m in made])).abs().flatten() * 255)
        qwen.append((batch["pixel_values"] - torch.cat([m["pixel_values"] for m in made])).abs().flatten() / QWEN_LEVEL)
    vggt, qwen = torch.cat(vggt), torch.cat(qwen)
    # Measured: VGGT max 4 levels of 1/255, mean 0.13; Qwen max 4.5 levels of 1/127.5, mean 0.34.
    assert 0 < vggt.max() <= 5 and vggt.mean() <= 0.5
    assert qwen.max() <= 6 and qwen.mean() <= 0.5


def test_numbered_ids_keep_their_links_where_the_release_loses_them(jpeg):
    """Ids like ``107/003.jpg`` (no ``step_`` in the name): the released builder finds no episode
    step in them, so it has no previous action and no next frame (its STOP sample falls back to
    the current frame); fnav orders the steps by the number and keeps both (docs/design.md,
    "Where fnav departs from the release")."""
    data = jpeg.dataset(*RELEASED_TRAINING)
    for sample_id, released in jpeg.released.items():
        sample = data.data.sample(data.by_id[sample_id], frames=False)
        assert released["prev_action_label"] == -1
        if sample["step"] > 0:
            assert sample["prev_action"] != -1
        if sample["action"] != 0:
            assert released["next_image"] is None and sample["next_frame_id"] is not None
