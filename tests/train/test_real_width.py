"""One training step at the real widths, on CPU: FutureNav at the Qwen3-VL-4B and VGGT-1B widths with
fewer layers, built, fed and stepped as the 4B recipe (``futurenav-4b-0k.yaml``) trains.

The depths: 2 decoder layers; the vision tower as deep as its deepstack taps need (the 4B's taps are
blocks 5, 11 and 17, so 18 blocks); VGGT's aggregator at 2 frame + 2 global blocks over a 2-block
DINOv2 patch embedding. Every width, the vocabulary (151,936) and the heads are the real ones, so
the 807M trainable parameters and their gradients take ~16 GiB at the optimizer step.

The batch: one sample of the loader (``training_dataset`` with the recipe's pixel settings, the
real Qwen3 tokenizer) at step t = 8 of a generated 640x480 episode: the full prompt of 9 frames
(8 of history and the current one), 300 image tokens each (2,800 tokens in all) and 490x644 for
VGGT, the previous action known and the next frame's target cached, so all four objectives have a
loss. About 75 s on 2 cores, 17 GiB at its peak (AdamW's step).

The step is the recipe's: ``init_distributed``, ``parallelize`` (activation checkpointing),
``build_optimizer``, ``autocast`` (bf16 compute over float32 master weights), the dataset's ``to_model_inputs``,
then clipping and AdamW as ``fnav_train.train.step`` does; the schedule's warmup is set to 0 so
the step runs at the recipe's peak lr 2e-5, the update bf16 weights would lose.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import pytest
import torch

from fnav_train.model.futurenav import FutureNavModel
from fnav_train.model.parameters import param_group_of
from fnav_train.model.presets import qwen3vl_4b_config
from fnav_train.run.loading import load_run_config
from fnav_train.run.model import autocast, weights_dtype
from fnav_train.run.resolved import resolve_run
from fnav_train.train.data import training_dataset
from fnav_train.train.distributed import init_distributed
from fnav_train.train.optim import build_optimizer
from fnav_train.train.parallel import parallelize
from fnav_helpers import needs_qwen_tokenizer, qwen_tokenizer_json

pytestmark = [pytest.mark.real_width, needs_qwen_tokenizer]

RECIPE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "futurenav-4b-0k.yaml"
DECODER_LAYERS, VGGT_BLOCKS = 2, 2
#: The step t of the sample trained on: frames 0..8 shown, the recipe's max_history 8 + the current one.
SAMPLE_STEP = 8
FRAME = (640, 480)
#: Frozen parameters by name: the vision tower but its mergers, the spatial encoder, and
#: inverse_next_proj (kept loadable, no objective uses it); the deepstack mergers too where the
#: recipe trains visual.merger alone (model.train_deepstack_mergers false, as released).
FROZEN_PREFIXES = ("model.visual.patch_embed.", "model.visual.pos_embed.", "model.visual.blocks.", "vggt.",
                   "inverse_next_proj.")
DEEPSTACK = "model.visual.deepstack_merger_list."
#: Elements of each trainable tensor compared before and after the step.
SAMPLED_ELEMENTS = 1 << 16


def real_width_qwen_config(decoder_layers: int):
    """Qwen3-VL-4B with ``decoder_layers`` decoder layers and the vision blocks its deepstack taps reach."""
    qwen = qwen3vl_4b_config()
    qwen.text_config.num_hidden_layers = decoder_layers
    qwen.vision_config.depth = max(qwen.vision_config.deepstack_visual_indexes) + 1
    return qwen


def frozen_prefixes(config) -> tuple[str, ...]:
    trains_deepstack = config.model.train_visual_merger and getattr(config.model, "train_deepstack_mergers", True)
    return FROZEN_PREFIXES + (() if trains_deepstack else (DEEPSTACK,))


def unreached_deepstack(names) -> set[str]:
    """Deepstack mergers whose output would enter a decoder layer the reduced depth lacks (merger k
    feeds decoder layer k: with 2 layers the third has none, so no gradient; at 36 layers it has)."""
    return {name for name in names if name.startswith(DEEPSTACK) and int(name.split(".")[3]) >= DECODER_LAYERS}


def _local(tensor: torch.Tensor) -> torch.Tensor:
    """This rank's tensor (an FSDP parameter or gradient is a DTensor; on one rank, all of it)."""
    return tensor.to_local() if hasattr(tensor, "to_local") else tensor


def _digest(tensor: torch.Tensor) -> bytes:
    return hashlib.sha256(_local(tensor).detach().contiguous().view(-1).view(torch.uint8).numpy()).digest()


def _sample(tensor: torch.Tensor) -> torch.Tensor:
    flat = _local(tensor).detach().reshape(-1)
    return flat[:: max(1, flat.numel() // SAMPLED_ELEMENTS)].clone()


def _episode_dataset(root):
    """One generated 640x480 R2R-CE episode of 10 steps, sharded, with a 2048-d target cache."""
    import fnav_data
    from fnav_data import synthetic
    from fnav_data.features import encode_features, encoders
    from fnav_data.conventions import source_spec

    fx = synthetic.write_vlnce(root / "src", n_episodes=1, size=FRAME, episode_len=(10, 10), seed=3)
    out = root / "ds"
    fnav_data.build_shards([source_spec("vlnce", fx.episodes_path, gt=fx.gt_path, frames=fx.frames_root)], out)
    encode_features(out, encoders.RandomPatchProjection(dim=2048), name="vggt")
    return out


@pytest.fixture(scope="module")
def step(tmp_path_factory):
    """Builds the model and the batch, runs one step; returns what the tests read."""
    torch.set_num_threads(2)
    dataset_dir = _episode_dataset(tmp_path_factory.mktemp("real-width"))
    config = load_run_config(RECIPE, [f"data.datasets=[{dataset_dir}]", "train.device=cpu",
                                      "schedule.warmup_steps=0"])
    context = init_distributed(config)
    try:
        run = resolve_run(config, None, tokenizer_file=str(qwen_tokenizer_json()))
        dataset = training_dataset(run, str(dataset_dir))
        index = next(i for i in range(len(dataset.data))
                     if len(dataset.data.sample(i, frames=False)["frame_ids"]) == SAMPLE_STEP + 1)
        batch = dataset.to_model_inputs(dataset.__getitems__([index]), context.device)

        spatial = dataclasses.replace(run.spatial, depth=VGGT_BLOCKS, backbone_depth=VGGT_BLOCKS)
        futurenav = dataclasses.replace(run.futurenav, spatial=spatial)
        torch.manual_seed(config.model.init_seed)
        model = FutureNavModel.from_qwen_config(real_width_qwen_config(DECODER_LAYERS), futurenav)
        model.hold_weights_in(weights_dtype(config))  # what build_model does for a model built from shapes
        module = parallelize(model, config, context)
        model.train()
        optimizer = build_optimizer(model, config)

        named = dict(model.named_parameters())
        frozen_before = {name: _digest(p) for name, p in named.items() if not p.requires_grad}
        trainable_before = {name: _sample(p) for name, p in named.items() if p.requires_grad}

        with autocast(config, context.device):
            output = module(**batch)
        output.loss.backward()
        gradients = {name: (float(_local(p.grad).float().norm()), _local(p.grad).dtype)
                     for name, p in named.items() if p.grad is not None}
        trainable = [p for p in named.values() if p.requires_grad]
        torch.nn.utils.clip_grad_norm_(trainable, config.optim.grad_clip)
        optimizer.step()

        # Names, not the model: nothing of its ~14 GiB outlives the fixture.
        return dict(
            config=config, batch=batch, parameters=set(named),
            trainable={name for name, p in named.items() if p.requires_grad},
            losses={name: float(value.detach()) for name, value in output.losses.items()},
            loss=float(output.loss.detach()),
            gradients=gradients,
            frozen=set(frozen_before),
            frozen_changed=[name for name, digest in frozen_before.items() if _digest(named[name]) != digest],
            moved={name: float((_sample(named[name]) != before).float().mean())
                   for name, before in trainable_before.items()},
            dtypes={name: _local(p).dtype for name, p in named.items() if p.requires_grad},
        )
    finally:
        context.close()


def test_the_batch_is_the_recipes_at_640x480(step):
    batch, config = step["batch"], step["config"]
    assert batch["image_grid_thw"].tolist() == [[1, 30, 40]] * (SAMPLE_STEP + 1)  # 480x640: 300 tokens an image
    assert tuple(batch["images_vggt"].shape) == (1, SAMPLE_STEP + 1, 3, 490, 644)
    assert int(batch["prev_action_labels"][0]) >= 0 and bool(batch["next_target_mask"][0])
    assert config.model.fusion_mode == "released" and config.train.activation_checkpointing


def test_every_objective_has_a_finite_loss(step):
    assert set(step["losses"]) == {"policy", "forward", "inverse", "gen"}
    assert all(math.isfinite(value) for value in step["losses"].values()), step["losses"]
    assert math.isfinite(step["loss"])


def test_every_trainable_group_gets_a_nonzero_gradient_and_the_frozen_parts_none(step):
    gradients, trainable = step["gradients"], step["trainable"]
    unreached = unreached_deepstack(trainable)
    zero = sorted(name for name in trainable - unreached if gradients.get(name, (0.0,))[0] == 0.0)
    assert not zero, f"trainable parameters without a gradient: {zero[:10]}"
    groups = {param_group_of(name) for name in trainable}
    assert groups == {"language_model", "merger", "heads"}
    for part in ("model.language_model.", "model.visual.merger.", "merger_vggt.", "forward_head.", "inverse_head.",
                 "gen_head."):
        assert any(name.startswith(part) and gradients[name][0] > 0 for name in gradients), part
    assert not set(gradients) & (step["frozen"] | unreached)
    assert step["frozen"] == {name for name in step["parameters"] if name.startswith(frozen_prefixes(step["config"]))}


def test_the_master_weights_and_their_gradients_are_float32(step):
    assert set(step["dtypes"].values()) == {torch.float32}
    assert {dtype for _, dtype in step["gradients"].values()} == {torch.float32}


def test_adamw_moves_every_trained_weight_and_leaves_the_frozen_ones_bit_identical(step):
    assert not step["frozen_changed"], step["frozen_changed"][:10]
    # At lr 2e-5 float32 weights take every update (bfloat16 ones near 0.02 would take almost none).
    unreached = unreached_deepstack(step["moved"])
    barely = {name: share for name, share in step["moved"].items() if share < 0.99 and name not in unreached}
    assert not barely, barely
