"""Released side of ``tests/train/test_released_agent.py``: the released evaluation agent
(``eval/agent.py``, ``FutureNav_R2R_Agent``) driven over fixed frames, recording what it gives
its model at every step.

    agent_episodes.py CHECKPOINT EPISODES_JSON SPATIAL_JSON OUT_DIR

``EPISODES_JSON``: ``[{"episode_id", "instruction", "frames": "<file>.npy"}]`` (uint8 ``[T, H, W, 3]``,
the frames of a fixed action sequence, beside the JSON). ``SPATIAL_JSON``: the sizes of the
spatial encoder (the released class builds VGGT-1B; see the stand-ins). For each episode,
``OUT_DIR/<episode_id>.pt`` holds per step: the prompt's ``input_ids``, ``pixel_values``,
``image_grid_thw``, the ``images_vggt`` given to the model, the current frame's streamed spatial
features, the frames the spatial cache holds after the step, the prefill's last logits, the
decoded text and the action.

Stand-ins, each for something this machine lacks (none changes what the agent computes):

* ``habitat.core.agent.Agent`` and ``habitat.utils.visualizations.maps``: the agent subclasses
  the first and imports the second; neither is used by ``reset`` / ``act``.
* ``torchvision``: none is built for this torch (2.15). ``qwen_vl_utils`` and VGGT's
  ``load_fn`` import it; the released agent uses ``ToTensor`` (PIL -> float ``[0, 1]``), and the
  Qwen2-VL processor transformers 4.57 forces whenever torchvision is installed
  (``FORCE_FAST_IMAGE_PROCESSOR``) calls ``F.resize`` and ``F.normalize``: restated below from
  torchvision's tensor kernels (``interpolate(..., antialias=True)``, ``(x - mean) / std``). Any
  other torchvision name raises.
* ``accelerate``'s placement: the agent loads with ``device_map={"": device}``, which transformers
  refuses without ``accelerate`` (not in the pinned released stack); on CPU that map is where
  ``from_pretrained`` puts the weights anyway, so the map is dropped for ``"cpu"`` alone.
* ``torch.cuda.get_device_capability``: the released ``forward`` calls it unconditionally (to
  pick the autocast dtype of a CUDA autocast that does nothing on CPU).
* the spatial encoder's size: ``Qwen3VLForFutureNav`` builds ``VGGT()`` (VGGT-1B, 24 + 24
  blocks) and a merger of context 2048; here the released ``Aggregator`` at ``SPATIAL_JSON``'s
  sizes (its DINOv2 cut to ``backbone_depth`` blocks) and the released ``VGGTMerger`` of context
  ``2 * embed_dim``, so the same code runs at a size 2 CPU cores can stream 200 frames through.

The model computes in float32 (``.float()`` after the agent loads it in bfloat16 as released;
the checkpoint is bfloat16, so no weight changes), as the fnav side does.
"""

from __future__ import annotations

import enum
import importlib.machinery
import json
import sys
import types
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as torch_functional

torch.set_num_threads(2)


# -- stand-ins ------------------------------------------------------------------------------------

def _module(name: str, **attributes) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__spec__ = importlib.machinery.ModuleSpec(name, None)  # importlib.util.find_spec asks for one
    module.__dict__.update(attributes)
    sys.modules[name] = module
    return module


def _install_habitat_standin() -> None:
    class Agent:  # habitat.core.agent.Agent: an interface with reset() and act(); nothing to inherit
        pass

    _module("habitat")
    _module("habitat.core")
    _module("habitat.core.agent", Agent=Agent)
    _module("habitat.utils")
    _module("habitat.utils.visualizations")
    _module("habitat.utils.visualizations.maps")


class InterpolationMode(enum.Enum):  # torchvision.transforms.InterpolationMode
    NEAREST = "nearest"
    NEAREST_EXACT = "nearest-exact"
    BILINEAR = "bilinear"
    BICUBIC = "bicubic"
    BOX = "box"
    HAMMING = "hamming"
    LANCZOS = "lanczos"


class ToTensor:  # torchvision.transforms.ToTensor on a PIL RGB image
    def __call__(self, picture):
        return torch.from_numpy(np.array(picture, dtype=np.uint8, copy=True)).permute(2, 0, 1).contiguous().float() \
            .div(255)


def _resize(image, size, interpolation=InterpolationMode.BILINEAR, antialias=True, max_size=None):
    """torchvision.transforms.v2.functional.resize of a float image tensor to ``size`` (h, w)."""
    if max_size is not None or len(size) != 2 or not image.is_floating_point():
        raise NotImplementedError(f"stand-in resize: float images to an explicit (h, w) only, got {size}")
    height, width = image.shape[-2:]
    if (int(size[0]), int(size[1])) == (height, width):
        return image  # torchvision returns the input itself
    mode = interpolation.value
    if mode not in ("bilinear", "bicubic"):
        raise NotImplementedError(f"stand-in resize: {mode}")
    shape = image.shape
    flat = image.reshape(-1, *shape[-3:])
    out = torch_functional.interpolate(flat, size=[int(size[0]), int(size[1])], mode=mode, align_corners=False,
                                       antialias=bool(antialias))
    return out.reshape(*shape[:-2], int(size[0]), int(size[1]))


def _normalize(image, mean, std, inplace=False):
    """torchvision.transforms.v2.functional.normalize of a float image tensor."""
    mean = torch.as_tensor(mean, dtype=image.dtype, device=image.device).view(-1, 1, 1)
    std = torch.as_tensor(std, dtype=image.dtype, device=image.device).view(-1, 1, 1)
    return (image.sub_(mean) if inplace else image.sub(mean)).div_(std)


def _refuse(module: str):
    def __getattr__(name):
        raise AttributeError(f"the torchvision stand-in has no {module}.{name}: the released code took a path "
                             "this test does not cover")
    return __getattr__


def _install_torchvision_standin() -> None:
    functional = _module("torchvision.transforms.v2.functional", resize=_resize, normalize=_normalize,
                         InterpolationMode=InterpolationMode, __getattr__=_refuse("transforms.v2.functional"))
    v2 = _module("torchvision.transforms.v2", functional=functional, __getattr__=_refuse("transforms.v2"))
    transforms = _module("torchvision.transforms", ToTensor=ToTensor, InterpolationMode=InterpolationMode, v2=v2,
                         __getattr__=_refuse("transforms"))
    io = _module("torchvision.io", __getattr__=_refuse("io"))
    _module("torchvision", __version__="0.30.0", transforms=transforms, io=io, __getattr__=_refuse("torchvision"))
    from transformers.utils import import_utils

    import_utils._torchvision_available, import_utils._torchvision_version = True, "0.30.0"


def _install_reduced_spatial_encoder(sizes: dict) -> None:
    from qwen_vl.model import modeling_qwen3_vl
    from qwen_vl.model.vggt.models.aggregator import Aggregator

    backbones = {384: "dinov2_vits14_reg", 768: "dinov2_vitb14_reg", 1024: "dinov2_vitl14_reg"}

    class ReducedVGGT(torch.nn.Module):  # VGGT() at the test's sizes: the aggregator is all FutureNav runs
        def __init__(self):
            super().__init__()
            self.aggregator = Aggregator(img_size=sizes["img_size"], patch_size=sizes["patch_size"],
                                         embed_dim=sizes["embed_dim"], depth=sizes["depth"],
                                         num_heads=sizes["num_heads"], num_register_tokens=sizes["num_register_tokens"],
                                         patch_embed=backbones[sizes["embed_dim"]])
            del self.aggregator.patch_embed.blocks[sizes["backbone_depth"]:]

    released_merger = modeling_qwen3_vl.VGGTMerger

    def merger(output_dim, hidden_dim, context_dim, spatial_merge_size=2):
        return released_merger(output_dim, hidden_dim, 2 * sizes["embed_dim"], spatial_merge_size)

    modeling_qwen3_vl.VGGT = ReducedVGGT
    modeling_qwen3_vl.VGGTMerger = merger


def _install_cpu_placement() -> None:
    from qwen_vl.model.modeling_qwen3_vl_obshead import Qwen3VLForFutureNav

    released = Qwen3VLForFutureNav.from_pretrained.__func__

    def from_pretrained(cls, *args, device_map=None, **kwargs):
        if device_map not in (None, {"": "cpu"}):
            raise NotImplementedError(f"the CPU stand-in places nothing but on the CPU, asked {device_map}")
        return released(cls, *args, **kwargs)

    Qwen3VLForFutureNav.from_pretrained = classmethod(from_pretrained)


# -- the episodes --------------------------------------------------------------------------------

def main(checkpoint: str, episodes_json: str, spatial_json: str, out_dir: str) -> None:
    _install_habitat_standin()
    _install_torchvision_standin()
    torch.cuda.get_device_capability = lambda *args: (8, 0)  # the release's autocast choice; CPU has no CUDA
    _install_reduced_spatial_encoder(json.loads(Path(spatial_json).read_text()))
    _install_cpu_placement()
    from agent import FutureNav_R2R_Agent  # eval/agent.py

    out = Path(out_dir)
    agent = FutureNav_R2R_Agent(checkpoint, str(out / "agent"), require_map=False, device="cpu")
    model = agent.model.float()
    step: dict = {}
    answers = []

    def before_forward(module, args, kwargs):
        if kwargs.get("pixel_values") is not None:  # the prefill (decoding steps carry no pixels)
            step.update(input_ids=kwargs["input_ids"][0].clone(), pixel_values=kwargs["pixel_values"].clone(),
                        image_grid_thw=kwargs["image_grid_thw"].clone(),
                        images_vggt=[image.clone() for image in kwargs["images_vggt"]])

    def after_forward(module, args, kwargs, output):
        if kwargs.get("pixel_values") is not None:
            step["logits"] = output.logits[0, -1].float().clone()

    def after_aggregator(module, args, output):
        tokens, patch_start, _ = output
        step.setdefault("spatial", []).append(tokens[-2][0, 0, patch_start:].clone())

    model.register_forward_pre_hook(before_forward, with_kwargs=True)
    model.register_forward_hook(after_forward, with_kwargs=True)
    model.vggt.aggregator.register_forward_hook(after_aggregator)
    call_model = agent._call_model

    def recording_call_model(images, instruction):
        answers.append(call_model(images, instruction))
        return answers[-1]

    agent._call_model = recording_call_model
    root = Path(episodes_json).parent
    for episode in json.loads(Path(episodes_json).read_text()):
        frames = np.load(root / episode["frames"])
        agent.reset()
        answers.clear()
        record = {key: [] for key in ("input_ids", "pixel_values", "image_grid_thw", "images_vggt", "spatial",
                                      "cached_frames", "logits", "actions")}
        observations = {"instruction": {"text": episode["instruction"]}}
        for rgb in frames:
            step.clear()
            action = agent.act({**observations, "rgb": rgb}, None, episode["episode_id"])["action"]
            if len(step["spatial"]) != 1:
                raise AssertionError(f"the spatial encoder ran {len(step['spatial'])} times in one step")
            for key in ("input_ids", "pixel_values", "image_grid_thw", "images_vggt", "logits"):
                record[key].append(step[key])
            record["spatial"].append(step["spatial"][0])
            record["cached_frames"].append(int(model.past_key_values_vggt[0][0].shape[2]))
            record["actions"].append(int(action))
        record["texts"] = list(answers)
        torch.save(record, out / f"{episode['episode_id']}.pt")
        print(f"episode {episode['episode_id']}: {len(frames)} steps, actions {record['actions']}")


if __name__ == "__main__":
    main(*sys.argv[1:])
