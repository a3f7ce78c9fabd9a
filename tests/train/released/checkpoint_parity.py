"""Released side of tests/train/test_released_model.py (issue 36, checkpoints both ways).

``python checkpoint_parity.py WORK`` with ``WORK/spec.json``, ``WORK/config.json`` (a Qwen3-VL config
in the released format, with the released extras ``lam``, ``reference_frame`` and
``vggt_merger_hidden_dim``), ``WORK/batch.safetensors`` and fnav's export in ``WORK/fnav-export``:

* released -> fnav: builds the released ``Qwen3VLForFutureNav`` (VGGT at the reduced depth, see
  released_model.py), makes every parameter random and saves it with the release's
  ``save_pretrained`` to ``WORK/released-checkpoint``; its outputs on the batch go to
  ``released-out.safetensors``;
* fnav -> released: loads ``WORK/fnav-export`` with the release's ``from_pretrained`` (its state
  dict compared with the export's files: ``export-load.json``) and writes its outputs on the same
  batch to ``export-out.safetensors``.
"""

from __future__ import annotations

import gc
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

import released_model as released


def outputs(model, batch: dict) -> dict[str, torch.Tensor]:
    with released.cpu_stand_ins(), torch.no_grad():
        output = model(**released.released_batch(batch))
    return {"logits": output.logits.float().contiguous(), "loss": output.loss[None]}


def main(work: Path) -> None:
    torch.set_num_threads(2)
    spec = json.loads((work / "spec.json").read_text())
    depths = spec["vggt_depth"], spec["vggt_backbone_depth"]
    batch = load_file(str(work / "batch.safetensors"))

    torch.manual_seed(spec["seed"])
    model = released.build(released.released_config(work / "config.json"), *depths)
    released.randomise(model, spec["seed"])
    model.save_pretrained(work / "released-checkpoint")
    save_file(outputs(model, batch), str(work / "released-out.safetensors"))
    del model
    gc.collect()

    model, info = released.load(work / "fnav-export", *depths)
    (work / "export-load.json").write_text(json.dumps(info))
    save_file(outputs(model, batch), str(work / "export-out.safetensors"))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
