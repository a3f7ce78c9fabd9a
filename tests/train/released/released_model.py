"""The released ``Qwen3VLForFutureNav`` built on CPU for the parity tests (released side only).

Shared by ``model_parity.py`` and ``checkpoint_parity.py``. Everything here drives the released code
unchanged except for the stand-ins below, each named, each for a call the release makes that a CPU
test cannot:

* **VGGT depth** (:func:`reduced_vggt_depth`): the released class builds VGGT-1B at full depth
  (24 aggregator block pairs over a 24-block DINOv2 ViT-L) in ``__init__``. It is constructed
  under a patched depth instead: the ``Aggregator`` the released ``VGGT`` builds gets
  ``depth=``, and the DINOv2 ``DinoVisionTransformer`` that its ``vit_large`` builds gets its
  own smaller ``depth=``. Widths, heads and everything else stay VGGT-1B's. It applies to
  ``__init__`` and to ``from_pretrained`` alike (which constructs through ``__init__``).
* **CUDA queries** (:func:`cpu_stand_ins`): the released ``forward`` calls
  ``torch.cuda.get_device_capability()`` unconditionally (to pick VGGT's autocast dtype), which
  raises without a GPU: the stand-in answers ``(8, 0)`` (an A100/H100: bfloat16). The same
  ``forward`` wraps VGGT in ``torch.amp.autocast('cuda', ...)``, which has no effect on CPU
  tensors (torch disables it, with a warning, where there is no CUDA): the stand-in makes that
  explicit, a ``'cuda'`` autocast becomes a null context, so VGGT runs in float32 as fnav's
  does on CPU. Every other autocast passes through.
* ``mode``: the released ``from_pretrained`` sets ``model.mode`` (None unless evaluating), which
  ``forward`` reads; a model built with ``__init__`` gets the same attribute here.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import json
from pathlib import Path
from unittest import mock

import torch

import qwen_vl
import qwen_vl.model.vggt.layers.vision_transformer as released_dinov2
import qwen_vl.model.vggt.models.vggt as released_vggt
from qwen_vl.model.modeling_qwen3_vl_obshead import Qwen3VLForFutureNav
from transformers import Qwen3VLConfig


@contextlib.contextmanager
def reduced_vggt_depth(depth: int, backbone_depth: int):
    """Stand-in: the released VGGT constructed with ``depth`` aggregator block pairs and a
    ``backbone_depth``-block DINOv2, all widths VGGT-1B's."""
    dinov2 = released_dinov2.DinoVisionTransformer

    def shallower_dinov2(*args, **kwargs):
        kwargs["depth"] = backbone_depth
        return dinov2(*args, **kwargs)

    aggregator = functools.partial(released_vggt.Aggregator, depth=depth)
    with mock.patch.object(released_vggt, "Aggregator", aggregator), \
            mock.patch.object(released_dinov2, "DinoVisionTransformer", shallower_dinov2):
        yield


@contextlib.contextmanager
def cpu_stand_ins():
    """Stand-ins for the released forward's CUDA-only calls (see the module doc)."""
    autocast = torch.amp.autocast

    def cpu_autocast(device_type, *args, **kwargs):
        if device_type == "cuda":
            return contextlib.nullcontext()
        return autocast(device_type, *args, **kwargs)

    with mock.patch.object(torch.cuda, "get_device_capability", lambda *args, **kwargs: (8, 0)), \
            mock.patch.object(torch.amp, "autocast", cpu_autocast):
        yield


def released_config(path: str | Path) -> Qwen3VLConfig:
    """A transformers-4.57 ``Qwen3VLConfig`` from a config.json the test wrote (the released
    format: ``rope_scaling`` + ``rope_theta``), with the released extras it carries."""
    values = json.loads(Path(path).read_text())
    values.pop("architectures", None)
    return Qwen3VLConfig(**values)


def build(config: Qwen3VLConfig, vggt_depth: int, vggt_backbone_depth: int) -> Qwen3VLForFutureNav:
    """The released model with its own random initialisation, float32, eval mode."""
    with reduced_vggt_depth(vggt_depth, vggt_backbone_depth):
        model = Qwen3VLForFutureNav(config)
    model.mode = None  # what the released from_pretrained sets
    return model.float().eval()


def load(path: str | Path, vggt_depth: int, vggt_backbone_depth: int) -> tuple[Qwen3VLForFutureNav, dict]:
    """The released ``Qwen3VLForFutureNav.from_pretrained`` of a checkpoint directory, float32,
    and how its state dict compares with the directory's files: ``missing`` (in the model, not
    in the files; a tied ``lm_head.weight`` aside), ``unexpected`` (in the files, not in the
    model) and ``different`` (loaded, not equal). The released ``from_pretrained`` cannot return
    transformers' loading info (it sets ``mode`` on whatever it got), hence the comparison."""
    from safetensors import safe_open

    with reduced_vggt_depth(vggt_depth, vggt_backbone_depth):
        model = Qwen3VLForFutureNav.from_pretrained(str(path), dtype=torch.float32)
    state = model.state_dict()
    stored = set()
    different = []
    for file in sorted(Path(path).glob("model*.safetensors")):
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                stored.add(key)
                if key in state and not torch.equal(state[key], handle.get_tensor(key)):
                    different.append(key)
    tied = {"lm_head.weight"} if model.config.tie_word_embeddings else set()
    info = {"missing": sorted(set(state) - stored - tied), "unexpected": sorted(stored - set(state)),
            "different": sorted(different)}
    return model.eval(), info


@torch.no_grad()
def randomise(model: torch.nn.Module, seed: int) -> None:
    """Makes every parameter that its initialiser left constant (norm weights at 1, biases at 0,
    layer scales) random as well, so that a swapped or ignored one shows in the outputs: ``c``
    becomes ``c * (1 + 0.1 N)``, ``0`` becomes ``0.02 N``. The rest keeps its random init."""
    generator = torch.Generator().manual_seed(seed)
    for _, parameter in sorted(model.named_parameters(), key=lambda item: item[0]):
        flat = parameter.detach().flatten()
        if flat.numel() == 0 or not bool((flat == flat[0]).all()):
            continue
        noise = torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype)
        value = float(flat[0])
        parameter.copy_(value * (1 + 0.1 * noise) if value != 0 else 0.02 * noise)


def released_set_model():
    """The released training script's ``set_model`` (``src/qwen_vl/train/train_qwen.py``), compiled
    from its source alone: importing that module imports the training stack (accelerate,
    DeepSpeed's sampler), which the released test stack does not hold. The function itself uses
    nothing but its arguments."""
    source = (Path(qwen_vl.__file__).parent / "train" / "train_qwen.py").read_text()
    tree = ast.parse(source)
    function = next(node for node in tree.body if isinstance(node, ast.FunctionDef) and node.name == "set_model")
    namespace: dict = {}
    exec(compile(ast.Module(body=[function], type_ignores=[]), "train_qwen.py", "exec"), namespace)
    return namespace["set_model"]


def set_released_trainable(model: Qwen3VLForFutureNav) -> None:
    """``set_model`` with the paper's choice (language model and LM head, the multimodal merger,
    not the vision tower): ``tune_mm_llm`` and ``tune_mm_mlp`` on, ``tune_mm_vision`` off. (VGGT
    frozen, ``merger_vggt`` trained, the heads left as built: trainable, used by no released loss.)"""

    class PaperArguments:
        tune_mm_llm = True
        tune_mm_mlp = True
        tune_mm_vision = False

    released_set_model()(PaperArguments, model)


def released_batch(tensors: dict[str, torch.Tensor]) -> dict:
    """The released forward's arguments from the batch the test wrote: its ``images_vggt`` is a
    list of ``[S_i, 3, H, W]`` per sample (fnav's ``[B, S, 3, H, W]`` cut at each sample's image
    count ``images_per_sample``), and it reads no ``mm_token_type_ids``."""
    counts = tensors["images_per_sample"].tolist()
    frames = tensors["images_vggt"]
    return dict(
        input_ids=tensors["input_ids"], attention_mask=tensors["attention_mask"], labels=tensors["labels"],
        pixel_values=tensors["pixel_values"], image_grid_thw=tensors["image_grid_thw"],
        images_vggt=[frames[b, :count].clone() for b, count in enumerate(counts)],
    )


__all__ = ["build", "cpu_stand_ins", "load", "randomise", "released_batch",
           "released_config", "released_set_model", "set_released_trainable"]
