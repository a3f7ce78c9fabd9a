"""The released FutureNav sample builder on a chat JSON file: every sample as the released trainer
makes it, saved for tests/train/test_released_samples.py to compare with fnav's shards + loader.

    released_samples.py ANNOTATIONS DATA_PATH PROCESSOR_DIR OUT

Runs ``LazySupervisedDatasetObsHead`` (``src/qwen_vl/data/data_qwen_obshead.py``) as
``src/qwen_vl/train/train_qwen.py`` sets it up: the release's ``DataArguments`` defaults, the
processor's image processor, the slow tokenizer (``use_fast=False``), online next-frame targets
(no precomputed features), then ``DataCollatorForObsHead`` over each sample alone and over the
first two samples together. Writes ``OUT/sample-K.pt`` per sample (in the dataset's shuffled
order, with its id: text, positions, grids, targets, the paths of its images), ``OUT/frames.pt``
(per image path, the Qwen pixels, VGGT image and next-frame target the builder made of it, and
the VGGT crop it handed the Qwen processor), ``OUT/batch-pair.pt`` and ``OUT/index.json``.

Stand-ins, each only where this environment lacks what the release's own stack has:
- torchvision (the release's requirements list it; it is not in this project's environment):
  VGGT's ``load_fn`` imports it only for ``transforms.ToTensor``, stood in for by the same
  operation (``uint8 HWC -> float32 CHW / 255``).
- ``AutoProcessor`` builds the video processor too, which needs torchvision: its image processor
  is taken from ``AutoImageProcessor`` instead, which, without torchvision, is transformers' slow
  ``Qwen2VLImageProcessor`` (the release, with torchvision, gets the fast one).
"""

from __future__ import annotations

import json
import os
import random
import sys
import types
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(2)


def _stand_in_torchvision() -> None:
    """``torchvision.transforms.ToTensor`` (all that VGGT's ``load_fn`` uses), when torchvision
    is absent: a PIL RGB image to ``float32 [3, H, W]`` in [0, 1], as torchvision computes it."""
    try:
        import torchvision  # noqa: F401
        return
    except ImportError:
        pass

    class ToTensor:  # stand-in: torchvision.transforms.ToTensor on 8-bit RGB PIL images
        def __call__(self, image):
            array = np.asarray(image, dtype=np.uint8)
            return torch.from_numpy(array.copy()).permute(2, 0, 1).contiguous().float().div(255)

    transforms = types.ModuleType("torchvision.transforms")
    transforms.ToTensor = ToTensor
    package = types.ModuleType("torchvision")
    package.transforms = transforms
    sys.modules["torchvision"], sys.modules["torchvision.transforms"] = package, transforms


class _ProcessorInputs:
    """What the released code hands the Qwen image processor, image by image (the VGGT crop):
    kept on the class, since the release deep-copies the processor before every call."""

    seen: list[torch.Tensor] = []


def _recording(image_processor):
    """``image_processor`` whose calls also record their images in ``_ProcessorInputs.seen``."""
    base = type(image_processor)

    class Recording(base):
        def __call__(self, images, *args, **kwargs):
            _ProcessorInputs.seen.append(torch.as_tensor(images).clone())
            return super().__call__(images, *args, **kwargs)

    image_processor.__class__ = Recording
    return image_processor


def main(annotations: str, data_path: str, processor_dir: str, out: str) -> None:
    import transformers
    from transformers import AutoImageProcessor, AutoProcessor

    import qwen_vl.data as released_data
    from qwen_vl.data.data_qwen_obshead import DataCollatorForObsHead, LazySupervisedDatasetObsHead
    from qwen_vl.train.argument import DataArguments, TrainingArguments

    # After transformers has looked for torchvision (and found none): it must not take the
    # stand-in for the real package.
    _stand_in_torchvision()

    released_data.data_dict["fnav_parity"] = {"annotation_path": annotations, "data_path": data_path, "tag": "3d"}
    data_args = DataArguments(dataset_use="fnav_parity")
    try:
        image_processor = AutoProcessor.from_pretrained(processor_dir).image_processor  # as train_qwen.py
    except ImportError:
        image_processor = AutoImageProcessor.from_pretrained(processor_dir)  # stand-in (module doc)
    data_args.image_processor = _recording(image_processor)
    data_args.model_type = "qwen3vl"
    # The release's default model_max_length (512) truncates a 9-image sample in the collator;
    # whatever a real run passed, it must hold the whole sample: take the tokenizer file's.
    model_max_length = json.loads(Path(processor_dir, "tokenizer_config.json").read_text())["model_max_length"]
    tokenizer = transformers.AutoTokenizer.from_pretrained(
        processor_dir, model_max_length=model_max_length, padding_side="right", use_fast=False)
    # The released dataset shuffles its samples with Python's unseeded RNG: seeded, the first two
    # (batch-pair.pt) are the same two every run, of different lengths, so the pair has padding.
    random.seed(0)
    dataset = LazySupervisedDatasetObsHead(tokenizer=tokenizer, data_args=data_args, vggt_features_path=None)
    collator = DataCollatorForObsHead(tokenizer=tokenizer)
    os.makedirs(out, exist_ok=True)
    frames: dict[str, dict[str, torch.Tensor]] = {}  # per image path: what the builder made of it
    index, items = [], []
    for k in range(len(dataset)):
        record = dataset.list_data_dict[k]
        _ProcessorInputs.seen.clear()
        # _get_item, not __getitem__: the latter would silently substitute the next sample on error.
        item = dataset._get_item(k)
        images = [os.path.join(data_path, p) for p in record["image"]]
        for path, pixels, grid, vggt, seen in zip(images, item["pixel_values"], item["image_grid_thw"],
                                                 item["images_vggt"], _ProcessorInputs.seen, strict=True):
            made = {"pixel_values": pixels, "image_grid_thw": grid, "images_vggt": vggt, "qwen_input": seen[0]}
            _keep_once(frames, path, made)
        next_index = dataset._next_step_map.get(k)
        next_image = dataset._last_image_path(dataset.list_data_dict[next_index if next_index is not None else k])
        next_vggt = item.get("next_frame_vggt_img")
        if next_vggt is not None:
            _keep_once(frames, next_image, {"next_frame_vggt_img": next_vggt})
        batch = collator([item])
        torch.save({
            "id": record["id"],
            "images": images,
            "next_image": next_image if next_vggt is not None else None,
            "input_ids": item["input_ids"],
            "labels": item["labels"],
            "position_ids": item["position_ids"],
            "image_grid_thw": torch.stack(item["image_grid_thw"]),
            "action_label": item["action_label"],
            "prev_action_label": item["prev_action_label"],
            "batch": {key: batch[key] for key in ("input_ids", "labels", "attention_mask", "position_ids",
                                                  "image_grid_thw", "action_labels", "prev_action_labels")},
        }, os.path.join(out, f"sample-{k}.pt"))
        index.append({"id": record["id"], "file": f"sample-{k}.pt"})
        if k < 2:
            items.append(item)
    torch.save(frames, os.path.join(out, "frames.pt"))
    pair = collator(items)
    torch.save({"ids": [e["id"] for e in index[:2]],
                **{key: pair[key] for key in ("input_ids", "labels", "attention_mask", "position_ids",
                                              "image_grid_thw")}},
               os.path.join(out, "batch-pair.pt"))
    summary = {"samples": index, "image_processor": type(image_processor).__mro__[1].__name__,
               "tokenizer": type(tokenizer).__name__, "max_pixels": data_args.max_pixels,
               "min_pixels": data_args.min_pixels,
               "default_model_max_length": TrainingArguments.__dataclass_fields__["model_max_length"].default}
    Path(out, "index.json").write_text(json.dumps(summary, indent=1))


def _keep_once(frames: dict, path: str, made: dict[str, torch.Tensor]) -> None:
    """Keeps what the builder made of the image at ``path``; a second sample showing the same image
    must get the same tensors (the builder is a function of the file), which is checked here."""
    kept = frames.setdefault(path, {})
    for key, tensor in made.items():
        if key in kept and not torch.equal(kept[key], tensor):
            raise AssertionError(f"{path}: the released builder made two different {key} of one image")
        kept.setdefault(key, tensor)


if __name__ == "__main__":
    main(*sys.argv[1:])
