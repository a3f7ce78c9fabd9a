"""What the spatial encoder's precision changes: float32 weights under bfloat16 autocast (what the
release runs, and fnav's default on GPUs with bf16) and weights cast to bfloat16, each against
plain float32, on random weights and random frames (no weights can be downloaded here).

    python bench/bench_vggt_precision.py [--device cuda] [--size 1b|medium] [--frames 4]

Reported per mode: the relative error of the patch features and of the pooled targets
(||x - x_fp32|| / ||x_fp32||), the worst absolute error, and the cosine similarity of pooled
targets, beside the size of the targets themselves. Random weights stand in for VGGT-1B's
structure, not its values: a trained model's error may differ, which is why the release's mode
(fp32 weights under autocast) is the default.
"""

from __future__ import annotations

import argparse
import time

import torch

from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder

SIZES = {
    "1b": VGGTConfig.vggt_1b(),
    # Same structure, a few times narrower and shallower, for a CPU.
    "medium": VGGTConfig(embed_dim=256, depth=6, num_heads=4, backbone_depth=6, backbone_num_heads=4),
}


def run(encoder: VGGTSpatialEncoder, frames: torch.Tensor) -> tuple[torch.Tensor, float]:
    start = time.perf_counter()
    patches = encoder.encode(frames).float()
    if frames.is_cuda:
        torch.cuda.synchronize()
    return patches, time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--size", choices=sorted(SIZES), default="medium")
    p.add_argument("--frames", type=int, default=4, help="frames per sequence (frame-causal attention)")
    p.add_argument("--height", type=int, default=490)
    p.add_argument("--width", type=int, default=644)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    torch.manual_seed(a.seed)
    config = SIZES[a.size]
    reference = VGGTSpatialEncoder(config).to(a.device)
    with torch.no_grad():  # random weights with the released scale of the special tokens replaced
        reference.aggregator.camera_token.normal_()
        reference.aggregator.register_token.normal_()
    frames = torch.rand(1, a.frames, 3, a.height, a.width, device=a.device)
    exact, t_exact = run(reference, frames)
    modes = {}
    autocast = VGGTSpatialEncoder(config, compute_dtype=torch.bfloat16).to(a.device)
    autocast.load_state_dict(reference.state_dict())
    modes["fp32 weights, bf16 autocast (release, default)"] = run(autocast, frames)
    cast = VGGTSpatialEncoder(config).to(a.device)
    cast.load_state_dict(reference.state_dict())
    cast.to(torch.bfloat16)
    modes["weights cast to bf16"] = run(cast, frames)

    pooled_exact = exact.mean(dim=2)
    print(f"\n### VGGT precision, {a.size} config ({sum(p.numel() for p in reference.parameters()) / 1e6:.0f}M "
          f"parameters, random), {a.frames} frames of {a.height}x{a.width}, {a.device}\n")
    print(f"float32 reference: {t_exact:.2f} s; |pooled target| rms {pooled_exact.pow(2).mean().sqrt():.4f}\n")
    print("| mode | patch features rel. error | max abs | pooled target rel. error | pooled max abs | "
          "pooled cosine (min over frames) | seconds |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, (patches, seconds) in modes.items():
        pooled = patches.mean(dim=2)
        rel = ((patches - exact).norm() / exact.norm()).item()
        pooled_rel = ((pooled - pooled_exact).norm() / pooled_exact.norm()).item()
        cosine = torch.nn.functional.cosine_similarity(pooled[0], pooled_exact[0], dim=-1).min().item()
        print(f"| {name} | {rel:.2e} | {(patches - exact).abs().max():.2e} | {pooled_rel:.2e} | "
              f"{(pooled - pooled_exact).abs().max():.2e} | {cosine:.6f} | {seconds:.2f} |")


if __name__ == "__main__":
    main()
