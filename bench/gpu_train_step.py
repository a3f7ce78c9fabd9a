"""One real-size FutureNav training step (Qwen3-VL-4B config + VGGT-1B, random weights) on GPU.

Batch: 1 sample, 9 frames of a 640x480 render: 9 x 300 Qwen3-VL image tokens and 9 frames of
490x644 for the spatial encoder. Reports step time (forward + backward + AdamW) for
policy-only vs all four objectives, and peak memory. Sized to finish in well under 5 minutes
on one H100 (bf16, gradient checkpointing).

    python bench/gpu_train_step.py            # needs CUDA
    python bench/gpu_train_step.py --tiny     # same code path, tiny configs, CPU
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from fnav_train import FutureNavConfig, FutureNavModel, ObjectiveConfig
from fnav_train.model.presets import qwen3vl_4b_config
from fnav_train.model.tiny import synthetic_batch, tiny_futurenav_config, tiny_qwen3vl_config


def build(tiny: bool, qwen_vocabulary: bool = False):
    """(model, qwen config, device, dtype, geometry): the real-size model in bf16 on CUDA with
    gradient checkpointing, or the tiny configs on CPU (the same code path; ``qwen_vocabulary``:
    the real vocabulary and 16-pixel patches, for batches from the loader)."""
    if tiny:
        device, dtype = torch.device("cpu"), torch.float32
        qwen_config = tiny_qwen3vl_config(**(dict(qwen_vocabulary=True, patch_size=16) if qwen_vocabulary else {}))
        config = tiny_futurenav_config()
        geometry = dict(image_grid=(4, 4), vggt_size=(56, 84), target_dim=64)
    else:
        if not torch.cuda.is_available():
            raise SystemExit("no CUDA device; run with --tiny to check the code path on CPU")
        device, dtype = torch.device("cuda"), torch.bfloat16
        qwen_config, config = qwen3vl_4b_config(), FutureNavConfig()
        geometry = dict(image_grid=(30, 40), vggt_size=(490, 644), target_dim=2048)
    torch.manual_seed(0)
    start = time.perf_counter()
    with torch.device(device):
        model = FutureNavModel.from_qwen_config(qwen_config, config)
    model.to(dtype)
    if not tiny:
        model.model.language_model.gradient_checkpointing_enable()
    print(f"built in {time.perf_counter() - start:.1f}s; trainable params "
          f"{sum(p.numel() for p in model.trainable_parameters()) / 1e9:.3f}B")
    return model, qwen_config, device, dtype, geometry


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="tiny configs on CPU (checks the code path)")
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    model, qwen_config, device, dtype, geometry = build(args.tiny)
    batch = synthetic_batch(qwen_config, images_per_sample=(9,), actions=(1,), prev_actions=(2,), prompt_tokens=96,
                            **geometry)
    batch = {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) for k, v in batch.items()}
    batch["next_target_mask"][:] = True
    model.train()

    results = {}
    for label, objectives in (("policy-only", ObjectiveConfig(forward=False, inverse=False, gen=False)),
                              ("all four", ObjectiveConfig())):
        model.set_objectives(objectives)
        optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-5, foreach=True)
        times = []
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        for step in range(args.steps + 1):
            if device.type == "cuda":
                torch.cuda.synchronize()
            tick = time.perf_counter()
            output = model(**batch)
            output.loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if step:  # first step warms up kernels and allocates optimizer state
                times.append(time.perf_counter() - tick)
        peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
        results[label] = (statistics.median(times), peak, {k: float(v.detach()) for k, v in output.losses.items()})
        del optimizer
        if device.type == "cuda":
            torch.cuda.empty_cache()

    print(f"device: {torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'}")
    print("| objectives | step s (median) | peak GiB | losses |")
    print("|---|---|---|---|")
    for label, (seconds, peak, losses) in results.items():
        print(f"| {label} | {seconds:.3f} | {peak:.1f} | {losses} |")
    policy, everything = results["policy-only"][0], results["all four"][0]
    print(f"auxiliary objectives overhead: {100 * (everything - policy) / policy:+.1f}%")


if __name__ == "__main__":
    main()
