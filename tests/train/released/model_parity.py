"""Released side of tests/train/test_released_model.py (issue 36, model parity).

``python model_parity.py WORK`` with ``WORK/config.json`` (the Qwen3-VL config in the released
format), ``WORK/cases.json`` and the ``case-*.safetensors`` batches the test wrote:

1. builds the released ``Qwen3VLForFutureNav`` (VGGT at the reduced depth of ``cases.json``, see
   released_model.py), makes every parameter random (seeded) and saves it with the release's own
   ``save_pretrained`` to ``WORK/released``: the one state dict both sides load;
2. drops it and loads ``WORK/released`` back with the release's ``from_pretrained``, writing
   how its state dict compares with the files to ``load_info.json``;
3. sets what trains as the released training script's ``set_model`` does (``trainable.json``);
   Qwen3-VL's deepstack mergers, which fnav trains as well, are then given gradients too, so that
   theirs are compared (it changes no other parameter's gradient);
4. runs each case's batch through the released ``forward`` (policy loss and logits, under the
   CPU stand-ins), with a backward pass where the case asks for one: ``out-NAME.safetensors``
   (``logits``, ``loss``) and ``grads-NAME.safetensors``;
5. runs the four head modules on ``heads-in.safetensors``: ``heads-out.safetensors``.
"""

from __future__ import annotations

import gc
import json
import resource
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

import released_model as released


def main(work: Path) -> None:
    torch.set_num_threads(2)
    spec = json.loads((work / "cases.json").read_text())
    depths = spec["vggt_depth"], spec["vggt_backbone_depth"]
    timings = {}

    start = time.perf_counter()
    torch.manual_seed(spec["seed"])
    model = released.build(released.released_config(work / "config.json"), *depths)
    released.randomise(model, spec["seed"])
    model.save_pretrained(work / "released")
    del model
    gc.collect()
    model, info = released.load(work / "released", *depths)
    (work / "load_info.json").write_text(json.dumps(info))
    timings["build_save_load"] = time.perf_counter() - start

    released.set_released_trainable(model)
    trainable = sorted(name for name, parameter in model.named_parameters() if parameter.requires_grad)
    (work / "trainable.json").write_text(json.dumps(trainable))
    model.visual.deepstack_merger_list.requires_grad_(True)

    with released.cpu_stand_ins():
        for case in spec["cases"]:
            start = time.perf_counter()
            name, backward = case["name"], case["backward"]
            model.config.reference_frame = case["reference_frame"]
            model.train(backward)
            model.zero_grad(set_to_none=True)
            batch = released.released_batch(load_file(str(work / f"case-{name}.safetensors")))
            with torch.set_grad_enabled(backward):
                output = model(**batch)
            if backward:
                output.loss.backward()
                grads = {key: parameter.grad.contiguous() for key, parameter in model.named_parameters()
                         if parameter.grad is not None}
                save_file(grads, str(work / f"grads-{name}.safetensors"))
                del grads
            save_file({"logits": output.logits.detach().float().contiguous(), "loss": output.loss.detach()[None]},
                      str(work / f"out-{name}.safetensors"))
            del output
            model.zero_grad(set_to_none=True)
            gc.collect()
            timings[name] = time.perf_counter() - start

    inputs = load_file(str(work / "heads-in.safetensors"))
    with torch.no_grad():
        outputs = {head: getattr(model, head)(value).contiguous() for head, value in inputs.items()}
    save_file(outputs, str(work / "heads-out.safetensors"))
    timings["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    (work / "released_timings.json").write_text(json.dumps(timings))
    print(json.dumps(timings))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
