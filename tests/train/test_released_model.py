"""fnav's FutureNavModel computes what the released ``Qwen3VLForFutureNav`` computes (issue 36,
items 1 and 4), the release run as a test oracle in its own interpreter (tests/released_stack.py;
its side is tests/train/released/model_parity.py and checkpoint_parity.py).

Item 1, model parity, at the Qwen3-VL-4B and VGGT-1B widths with fewer layers (2 decoder layers;
18 vision blocks, the depth the 4B deepstack indexes 5, 11, 17 need; VGGT with 2 aggregator block
pairs over a 2-block DINOv2, constructed on the released side under a patched depth): one state
dict, written by the release's ``save_pretrained`` from random weights and loaded by both sides,
the same batch of 9 frames at 640x480 with the real vocabulary. The released forward computes
the logits and the language-model loss only (its world-model losses are not released), so those,
the gradients of every trainable parameter, and each of the four head modules on the same input
are what is compared. Smaller batches: the other reference frame, and a batch of two samples,
where the release stretches the batch's spatial features over every sample (a leak fnav does not
reproduce: a documented departure).

Item 4, checkpoints both ways, at a tiny text width with the real vocabulary (VGGT-1B widths,
reduced depth): a released ``save_pretrained`` directory loads with
``FutureNavModel.from_released_checkpoint`` and gives the released outputs; an fnav export loads
with the released ``from_pretrained`` and gives fnav's.

The released side's stand-ins (tests/train/released/released_model.py): VGGT built under a
patched depth; ``torch.cuda.get_device_capability`` answering (8, 0) and the ``'cuda'`` autocast
around VGGT a null context (CPU tensors: VGGT runs in float32 on both sides).

Tolerances (float32 on both sides): the two stacks (transformers 4.57 and 5.x, fnav's own VGGT,
vision-tower modules and fusion) compute the same sums in different orders, so they agree to
float32 rounding grown through the network, not bit for bit. Measured here: logits within 1.1e-6
of their largest value, the loss within 1e-7 (often exactly), gradients within 8.5e-6 per tensor
(relative norm), the heads exactly. The bounds are 12 to 25 times that; the smallest differences
planted on purpose (the policy loss scaled by 1 + 1e-4, the fusion alpha by 1.01, one head's GELU
replaced by its tanh approximation) each fail them.

Run time here (2 cores): ~5.5 minutes, ~3 of them the released side (its 9-frame forward and
backward alone ~2); peak resident memory ~15 GiB in the released process (the release computes the
logits over all ~2800 positions and 151936 tokens, 1.7 GB a copy), ~13 GiB in the test's (loaded
files' pages included). One model per process, one process at a time.
"""

from __future__ import annotations

import json
import logging
import resource
import time

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from transformers import Qwen3VLConfig

from fnav_data import synthetic
from fnav_data.pixels import process_images
from fnav_data.text import ChatTokenizer, image_token_counts
from fnav_helpers import needs_qwen_tokenizer, qwen_tokenizer_json
from fnav_train import FutureNavModel
from fnav_train.actions import ACTION_NAMES
from fnav_train.model.config import FutureNavConfig, ObjectiveConfig
from fnav_train.model.export import export_released, released_qwen_config
from fnav_train.model.presets import qwen3vl_4b_config
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.tiny import tiny_qwen3vl_config
from released_stack import needs_release, released_python

pytestmark = [needs_release, needs_qwen_tokenizer]

VGGT_DEPTH, VGGT_BACKBONE_DEPTH = 2, 2
#: VGGT-1B's widths with the released side's reduced depth.
REDUCED_VGGT = VGGTConfig(depth=VGGT_DEPTH, backbone_depth=VGGT_BACKBONE_DEPTH)
#: The DPT heads of the released VGGT: in every released checkpoint, never run; fnav skips them.
VGGT_HEADS = ("vggt.point_head.", "vggt.depth_head.")
SEED = 36
INSTRUCTION = "Walk past the sofa, turn left at the kitchen and stop at the door."

#: Relative bounds (see the module doc): logits and loss, |a - b|max / |b|max; gradients, per
#: tensor, ||a - b|| / ||b||; head outputs, |a - b|max / |b|max.
LOGITS_RTOL = 2e-5
LOSS_RTOL = 2e-6
GRAD_RTOL = 1e-4
HEAD_RTOL = 1e-5


def reduced_4b_config() -> Qwen3VLConfig:
    """Qwen3-VL-4B's widths, real vocabulary and token ids; 2 decoder layers and the vision
    depth its deepstack indexes need."""
    values = qwen3vl_4b_config().to_dict()
    values["text_config"]["num_hidden_layers"] = 2
    values["vision_config"]["depth"] = 1 + max(values["vision_config"]["deepstack_visual_indexes"])
    return Qwen3VLConfig.from_dict(values)


def frames_batch(images_per_sample, actions, size=(640, 480), vggt_width=644, seed=0) -> dict[str, torch.Tensor]:
    """A loader-shaped batch: real JPEG frames of ``size`` through fnav-data's image path, the
    released prompt through the real Qwen3 tokenizer, right-padded; ``images_per_sample`` says
    which of the ``images_vggt`` frames are a sample's own (the released side cuts them out)."""
    chat = ChatTokenizer(qwen_tokenizer_json())
    frames = [synthetic.make_frame(seed + k, size=size) for k in range(sum(images_per_sample))]
    pixels = process_images(frames, return_tensors="pt", vggt_width=vggt_width)
    counts = image_token_counts(pixels["image_grid_thw"])
    samples, start = [], 0
    for count, action in zip(images_per_sample, actions):
        samples.append(chat.encode(INSTRUCTION, counts[start:start + count], ACTION_NAMES[action]))
        start += count
    text = chat.collate(samples)
    vggt = pixels["images_vggt"]
    images_vggt = torch.zeros(len(images_per_sample), max(images_per_sample), *vggt.shape[1:])
    start = 0
    for b, count in enumerate(images_per_sample):
        images_vggt[b, :count] = vggt[start:start + count]
        start += count
    return {**{key: value.contiguous() for key, value in text.items()},
            "pixel_values": pixels["pixel_values"].clone(), "image_grid_thw": pixels["image_grid_thw"].clone(),
            "images_vggt": images_vggt, "images_per_sample": torch.tensor(images_per_sample)}


def model_batch(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {key: value for key, value in tensors.items() if key != "images_per_sample"}


def _blocks(got: torch.Tensor, want: torch.Tensor, size: int = 1 << 22):
    """Both tensors a block of elements at a time in float64 (an embedding gradient is 1.6 GB)."""
    assert got.shape == want.shape, (got.shape, want.shape)
    got, want = got.reshape(-1), want.reshape(-1)
    for start in range(0, got.numel(), size):
        yield got[start:start + size].double(), want[start:start + size].double()


def relative_max_error(got: torch.Tensor, want: torch.Tensor) -> float:
    """``max |got - want| / max |want|``."""
    difference = scale = 0.0
    for a, b in _blocks(got, want):
        difference, scale = max(difference, float((a - b).abs().max())), max(scale, float(b.abs().max()))
    return difference / scale


def relative_norm_error(got: torch.Tensor, want: torch.Tensor) -> float:
    """``||got - want|| / ||want||``."""
    difference = squared = 0.0
    for a, b in _blocks(got, want):
        difference, squared = difference + float((a - b).square().sum()), squared + float(b.square().sum())
    return (difference / max(squared, 1e-300)) ** 0.5


# ----------------------------------------------------------------------------- item 1: cases
#: name, reference frame, images per sample, their actions, frame size, VGGT width, backward pass,
#: the first frame's seed (a sample alone has the frames it has in the batch).
CASES = [
    ("main", "last", (9,), (2,), (640, 480), 644, True, 0),       # the batch, the training default
    ("first", "first", (3,), (1,), (320, 240), 322, False, 0),    # the other reference frame
    ("batch", "last", (2, 1), (3, 0), (320, 240), 322, False, 100),  # two samples together ...
    ("alone-0", "last", (2,), (3,), (320, 240), 322, False, 100),   # ... and each on its own
    ("alone-1", "last", (1,), (0,), (320, 240), 322, False, 102),
]


def case_batches() -> dict[str, dict[str, torch.Tensor]]:
    return {name: frames_batch(images, actions, size=size, vggt_width=width, seed=seed)
            for name, _, images, actions, size, width, _, seed in CASES}


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    """Runs the released side once: returns its work directory and the batches."""
    work = tmp_path_factory.mktemp("released-model")
    config = released_qwen_config(reduced_4b_config())
    (work / "config.json").write_text(json.dumps(config))
    batches = case_batches()
    for name, tensors in batches.items():
        save_file(tensors, str(work / f"case-{name}.safetensors"))
    cases = [dict(name=name, reference_frame=frame, backward=backward) for name, frame, *_, backward, _ in CASES]
    spec = dict(seed=SEED, vggt_depth=VGGT_DEPTH, vggt_backbone_depth=VGGT_BACKBONE_DEPTH, cases=cases)
    (work / "cases.json").write_text(json.dumps(spec))
    hidden = reduced_4b_config().text_config.hidden_size
    generator = torch.Generator().manual_seed(SEED)
    head_inputs = {name: torch.randn(4, width, generator=generator) for name, width in (
        ("inverse_head", 4 * hidden), ("forward_head", 2 * hidden), ("gen_head", 2 * hidden),
        ("inverse_next_proj", REDUCED_VGGT.feature_dim))}
    save_file(head_inputs, str(work / "heads-in.safetensors"))
    start = time.perf_counter()
    released_python("model_parity.py", work, timeout=1500)
    print(f"released side: {time.perf_counter() - start:.0f} s", (work / "released_timings.json").read_text())
    return work, batches


@pytest.fixture(scope="module")
def fnav_model(parity, caplog_module):
    """fnav's model loaded from the released save_pretrained directory, policy objective only
    (the only loss the release computes), float32."""
    work, _ = parity
    base = FutureNavConfig(spatial=REDUCED_VGGT, objectives=ObjectiveConfig(forward=False, inverse=False, gen=False))
    config, _ = FutureNavModel.released_config(work / "released", base=base)
    model, report = FutureNavModel.from_released_checkpoint(work / "released", config)
    return model, report


@pytest.fixture(scope="module")
def caplog_module():
    """The warnings logged while the module's models load (a backbone key left at its initial
    value, or one ignored, is logged by ``from_released_checkpoint``)."""
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    handler = Keep(level=logging.WARNING)
    logging.getLogger().addHandler(handler)
    yield records
    logging.getLogger().removeHandler(handler)


@pytest.fixture(scope="module")
def fnav_main(parity, fnav_model):
    """fnav's forward and backward on the main batch: the logits, the policy loss, the gradients.
    The logits are the LM head over the hidden states of that same forward (fnav's label-free
    forward returns exactly that; one pass at this size is ~1 minute here)."""
    _, batches = parity
    model, _ = fnav_model
    model.config.reference_frame = "last"
    model.train()
    model.zero_grad(set_to_none=True)
    captured = {}
    hook = model.model.register_forward_hook(
        lambda module, args, output: captured.update(hidden=output.last_hidden_state))
    try:
        output = model(**model_batch(batches["main"]))
    finally:
        hook.remove()
    output.loss.backward()
    with torch.no_grad():
        logits = model.lm_head(captured.pop("hidden").detach())
    grads = {name: parameter.grad for name, parameter in model.named_parameters() if parameter.grad is not None}
    for parameter in model.parameters():  # kept in `grads`; the model's own slots freed for the next tests
        parameter.grad = None
    model.eval()
    print(f"fnav side: peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.1f} GiB")
    return {"logits": logits, "loss": output.losses["policy"].detach(), "grads": grads}


def test_one_state_dict_loads_strictly_into_both(parity, fnav_model, caplog_module):
    work, _ = parity
    model, report = fnav_model
    info = json.loads((work / "load_info.json").read_text())
    assert all(not keys for keys in info.values()), f"the released from_pretrained of its own save: {info}"
    assert not [r.getMessage() for r in caplog_module if "left" in r.getMessage() and "initial" in r.getMessage()]
    # fnav skips exactly VGGT's DPT heads; everything else is loaded and equal to the file.
    assert report.ignored and all(key.startswith(VGGT_HEADS) for key in report.ignored)
    state = model.state_dict()
    checked = set()
    for file in sorted((work / "released").glob("model*.safetensors")):
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                if key.startswith(VGGT_HEADS):
                    continue
                assert torch.equal(state[key], handle.get_tensor(key)), key
                checked.add(key)
    # Qwen3-VL-4B ties its LM head to the embeddings: the released save writes it once, both tie it.
    assert model.qwen_config.tie_word_embeddings and "lm_head.weight" not in checked
    assert model.lm_head.weight is model.model.language_model.embed_tokens.weight
    assert checked | {"lm_head.weight"} == set(state)


def test_logits_and_policy_loss_equal_the_release_on_9_frames_at_640x480(parity, fnav_main):
    work, batches = parity
    assert batches["main"]["image_grid_thw"].tolist() == [[1, 30, 40]] * 9
    assert tuple(batches["main"]["images_vggt"].shape) == (1, 9, 3, 490, 644)
    logits = fnav_main["logits"][0]
    with safe_open(str(work / "out-main.safetensors"), framework="pt") as handle:
        released_loss = handle.get_tensor("loss")[0]
        released_logits = handle.get_slice("logits")
        assert list(released_logits.get_shape()) == [1, *logits.shape]
        # A block of positions at a time: the logits are 1.7 GB.
        difference, scale = 0.0, 0.0
        for start in range(0, logits.shape[0], 256):
            for a, b in _blocks(logits[start:start + 256], released_logits[0:1, start:start + 256][0]):
                difference, scale = max(difference, float((a - b).abs().max())), max(scale, float(b.abs().max()))
    error = difference / scale
    loss_error = relative_max_error(fnav_main["loss"], released_loss)
    print(f"main: logits {error:.2e} (of {logits.shape[0]} positions), loss {float(fnav_main['loss']):.6f} vs "
          f"{float(released_loss):.6f} ({loss_error:.2e})")
    assert error < LOGITS_RTOL
    assert loss_error < LOSS_RTOL


def test_gradients_of_every_trainable_parameter_equal_the_release(parity, fnav_main, fnav_model):
    work, _ = parity
    model, _ = fnav_model
    grads = fnav_main["grads"]
    trainable = {name for name, parameter in model.named_parameters() if parameter.requires_grad}
    with safe_open(str(work / "grads-main.safetensors"), framework="pt") as handle:
        released_names = set(handle.keys())
        # The same parameters get a gradient: fnav's trainable ones the policy loss reaches.
        assert set(grads) == released_names
        assert set(grads) <= trainable
        errors = {name: relative_norm_error(grads[name], handle.get_tensor(name)) for name in sorted(grads)}
    worst = sorted(errors.items(), key=lambda item: -item[1])[:5]
    print(f"gradients of {len(errors)} tensors; worst {worst}")
    assert all(error < GRAD_RTOL for error in errors.values()), worst
    # Trainable but reached by no gradient here: the third deepstack merger (2 decoder layers take
    # two deepstack features), on both sides alike.
    unreached = {name for name in trainable if name.startswith("model.visual.deepstack_merger_list.2.")}
    assert trainable - set(grads) == unreached


def test_what_trains_is_what_the_released_training_script_trains(parity, fnav_model):
    """The released ``set_model`` (language model + LM head, ``visual.merger``, ``merger_vggt``;
    the heads it leaves trainable, used by no released loss). fnav trains Qwen3-VL's deepstack
    mergers as well (``train_deepstack_mergers``, default True, a departure); with it False, the
    release's set."""
    work, _ = parity
    model, _ = fnav_model
    released = set(json.loads((work / "trainable.json").read_text()))
    heads = ("forward_head.", "inverse_head.", "gen_head.", "inverse_next_proj.")
    released_without_heads = {name for name in released if not name.startswith(heads)}

    def trainable():
        return {name for name, parameter in model.named_parameters() if parameter.requires_grad}

    ours = trainable()
    deepstack = {name for name in ours if name.startswith("model.visual.deepstack_merger_list.")}
    assert deepstack and ours - deepstack == released_without_heads
    model.config.train_deepstack_mergers = False
    model.apply_trainable_policy()
    try:
        assert trainable() == released_without_heads
    finally:
        model.config.train_deepstack_mergers = True
        model.apply_trainable_policy()


def test_the_other_reference_frame_equals_the_release(parity, fnav_model):
    work, batches = parity
    model, _ = fnav_model
    model.config.reference_frame = "first"
    try:
        logits, loss = fnav_forward(model, batches["first"])
    finally:
        model.config.reference_frame = "last"
    released = load_file(str(work / "out-first.safetensors"))
    assert relative_max_error(logits, released["logits"]) < LOGITS_RTOL
    assert relative_max_error(loss, released["loss"][0]) < LOSS_RTOL
    # The reference frame matters: the main reference frame ("last") gives other logits.
    other, _ = fnav_forward(model, batches["first"])
    assert relative_max_error(other, released["logits"]) > 100 * LOGITS_RTOL


def fnav_forward(model, tensors):
    batch = model_batch(tensors)
    with torch.no_grad():
        logits = model(**{**batch, "labels": None}).logits
        loss = model(**batch).losses["policy"]
    return logits, loss


def test_a_batch_of_two_samples_the_release_leaks_across_samples_fnav_does_not(parity, fnav_model):
    """The release stretches the spatial features of all samples of a batch over all their image
    tokens, so each sample's image tokens get the others' features; fnav stretches each sample's
    over its own (``fusion_mode="released"`` equals the release at batch size 1 only). Shown side
    by side: the released batch differs from each released sample alone, fnav's batch equals
    them."""
    work, batches = parity
    model, _ = fnav_model
    batch = batches["batch"]
    lengths = batch["attention_mask"].sum(1).tolist()
    released_batch = load_file(str(work / "out-batch.safetensors"))
    alone = [load_file(str(work / f"out-alone-{b}.safetensors")) for b in range(2)]
    ours, ours_loss = fnav_forward(model, batch)
    for b, length in enumerate(lengths):
        want = alone[b]["logits"][0]
        assert want.shape[0] == length
        released_error = relative_max_error(released_batch["logits"][b, :length], want)
        our_error = relative_max_error(ours[b, :length], want)
        print(f"sample {b}: released batch vs alone {released_error:.2e}, fnav batch vs released alone {our_error:.2e}")
        assert released_error > 100 * LOGITS_RTOL, "the release leaks across samples"
        assert our_error < LOGITS_RTOL
    # The batch's policy loss is the token-weighted mean of the samples' own.
    labelled = [int((batch["labels"][b, 1:] != -100).sum()) for b in range(2)]
    want_loss = sum(n * alone[b]["loss"][0] for b, n in enumerate(labelled)) / sum(labelled)
    assert relative_max_error(ours_loss, want_loss) < LOSS_RTOL
    assert relative_max_error(released_batch["loss"][0], want_loss) > LOSS_RTOL


def test_each_head_module_equals_the_release(parity, fnav_model):
    work, _ = parity
    model, _ = fnav_model
    inputs = load_file(str(work / "heads-in.safetensors"))
    released = load_file(str(work / "heads-out.safetensors"))
    assert set(released) == {"inverse_head", "forward_head", "gen_head", "inverse_next_proj"}
    with torch.no_grad():
        for name, value in inputs.items():
            got = getattr(model, name)(value)
            assert got.shape == released[name].shape, name
            error = relative_max_error(got, released[name])
            print(f"{name}: {error:.2e}")
            assert error < HEAD_RTOL, name


# ---------------------------------------------------------------------- item 4: checkpoints
#: The released extras a checkpoint carries, away from their defaults so that reading them counts.
CHECKPOINT_SETTINGS = dict(fusion_alpha=0.3, reference_frame="last", merger_hidden_dim=256)
POLICY_ONLY = ObjectiveConfig(forward=False, inverse=False, gen=False)


@torch.no_grad()
def randomise(model: torch.nn.Module, seed: int) -> None:
    """fnav's side of the released side's rule: each parameter its initialiser left constant
    (norms, biases) made random, ``c`` -> ``c (1 + 0.1 N)``, ``0`` -> ``0.02 N``."""
    generator = torch.Generator().manual_seed(seed)
    for _, parameter in sorted(model.named_parameters(), key=lambda item: item[0]):
        flat = parameter.detach().flatten()
        if flat.numel() and bool((flat == flat[0]).all()):
            noise = torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype)
            value = float(flat[0])
            parameter.copy_(value * (1 + 0.1 * noise) if value != 0 else 0.02 * noise)


def tiny_real_vocabulary_config() -> Qwen3VLConfig:
    """A tiny Qwen3-VL with the real vocabulary, its LM head tied to the embeddings as
    Qwen3-VL-4B's is (so a checkpoint holds the matrix once and each loader must tie it)."""
    config = tiny_qwen3vl_config(qwen_vocabulary=True, patch_size=16)
    config.tie_word_embeddings = True
    return config


def fnav_outputs(model: FutureNavModel, tensors) -> dict[str, torch.Tensor]:
    logits, loss = fnav_forward(model, tensors)
    return {"logits": logits, "loss": loss}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """An fnav export for the released loader, then the released side (which also saves a
    checkpoint of its own): returns the work directory, the batch and fnav's outputs."""
    work = tmp_path_factory.mktemp("released-checkpoints")
    batch = frames_batch((3,), (1,), size=(320, 240), vggt_width=322, seed=7)
    save_file(batch, str(work / "batch.safetensors"))
    qwen = tiny_real_vocabulary_config()
    torch.manual_seed(SEED)
    settings = FutureNavConfig(spatial=REDUCED_VGGT, fusion_mode="released", objectives=POLICY_ONLY,
                               **CHECKPOINT_SETTINGS)
    model = FutureNavModel.from_qwen_config(qwen, settings)
    randomise(model, SEED)
    model.eval()
    assert export_released(model, work / "fnav-export").tied_lm_head  # written once, as Qwen3-VL-4B's
    ours = fnav_outputs(model, batch)
    del model
    config = released_qwen_config(qwen)
    config.update(lam=CHECKPOINT_SETTINGS["fusion_alpha"], reference_frame=CHECKPOINT_SETTINGS["reference_frame"],
                  vggt_merger_hidden_dim=CHECKPOINT_SETTINGS["merger_hidden_dim"])
    (work / "config.json").write_text(json.dumps(config))
    spec = dict(seed=SEED, vggt_depth=VGGT_DEPTH, vggt_backbone_depth=VGGT_BACKBONE_DEPTH)
    (work / "spec.json").write_text(json.dumps(spec))
    released_python("checkpoint_parity.py", work)
    return work, batch, ours


def test_a_released_save_pretrained_checkpoint_loads_with_from_released_checkpoint(checkpoints):
    work, batch, _ = checkpoints
    path = work / "released-checkpoint"
    settings, notes = FutureNavModel.released_config(path, base=FutureNavConfig(spatial=REDUCED_VGGT,
                                                                                objectives=POLICY_ONLY))
    assert (settings.fusion_mode, settings.fusion_alpha, settings.reference_frame, settings.merger_hidden_dim) == (
        "released", 0.3, "last", 256)
    assert "from config.json" in notes[0]
    model, report = FutureNavModel.from_released_checkpoint(path, settings)
    assert report.ignored and all(key.startswith(VGGT_HEADS) for key in report.ignored)
    assert model.lm_head.weight is model.model.language_model.embed_tokens.weight
    model.eval()
    ours = fnav_outputs(model, batch)
    released = load_file(str(work / "released-out.safetensors"))
    assert relative_max_error(ours["logits"], released["logits"]) < LOGITS_RTOL
    assert relative_max_error(ours["loss"], released["loss"][0]) < LOSS_RTOL


def test_an_fnav_export_loads_with_the_released_from_pretrained(checkpoints):
    work, _, ours = checkpoints
    info = json.loads((work / "export-load.json").read_text())
    # Only VGGT's DPT heads, which fnav neither has nor writes (never run), are left at the
    # released initialisation; everything in the export is loaded as written.
    assert info["missing"] and all(key.startswith(VGGT_HEADS) for key in info["missing"])
    assert info["unexpected"] == [] and info["different"] == []
    released = load_file(str(work / "export-out.safetensors"))
    assert relative_max_error(ours["logits"], released["logits"]) < LOGITS_RTOL
    assert relative_max_error(ours["loss"], released["loss"][0]) < LOSS_RTOL
