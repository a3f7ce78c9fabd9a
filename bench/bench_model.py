"""Cost of FutureNav's auxiliary objectives and of policy-only inference.

Compares, on the same batch, a training step (forward + backward) with the policy loss only
against all four objectives, for a tiny and a medium random-weight config, and times
policy-only prefill against the bare Qwen3-VL backbone. Medians of several runs.

    /root/.cache/fnav/venv/bin/python bench/bench_model.py [--runs 7] [--device cpu|cuda]

Peak memory: CUDA peak allocation on GPU; on CPU the bytes saved for backward (activation
memory, the part the heads can add to).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch
from transformers import Qwen3VLForConditionalGeneration

from fnav_train import FutureNavModel, ObjectiveConfig
from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "train"))
from tiny_batches import synthetic_batch  # noqa: E402 (test scaffolding, from tests/train)

POLICY_ONLY = ObjectiveConfig(forward=False, inverse=False, gen=False)
ALL_FOUR = ObjectiveConfig()
CONFIGS = {
    "tiny (h=64, 2 layers)": dict(hidden=64, layers=2),
    "medium (h=512, 6 layers)": dict(hidden=512, layers=6),
}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


class _SavedBytes:
    def __init__(self):
        self.total = 0

    def pack(self, tensor):
        self.total += tensor.numel() * tensor.element_size()
        return tensor


def one_step(model, batch, device):
    """One forward+backward: (seconds, peak or saved-for-backward bytes)."""
    model.zero_grad(set_to_none=True)
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    saved = _SavedBytes()
    start = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(saved.pack, lambda t: t):
        loss = model(**batch).loss
    loss.backward()
    _sync(device)
    seconds = time.perf_counter() - start
    return seconds, torch.cuda.max_memory_allocated() if device.type == "cuda" else saved.total


def train_step_costs(model, batch, device, runs, settings):
    """Median step time and memory per objective setting, the settings interleaved run by run
    so that warm-up and load drift fall on every side alike."""
    times = {name: [] for name in settings}
    memory = {}
    for run in range(runs + 2):
        for name, objectives in settings.items():
            model.set_objectives(objectives)
            seconds, memory[name] = one_step(model, batch, device)
            if run >= 2:  # warm-up runs excluded
                times[name].append(seconds)
    return {name: (statistics.median(t), memory[name]) for name, t in times.items()}


@torch.no_grad()
def latency(fn, device, runs):
    times = []
    for run in range(runs + 2):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        if run >= 2:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    rows = []
    for label, sizes in CONFIGS.items():
        torch.manual_seed(0)
        qwen_config = tiny_qwen3vl_config(**sizes)
        backbone = Qwen3VLForConditionalGeneration(qwen_config)
        model = FutureNavModel(backbone, tiny_futurenav_config()).to(device)
        batch = {k: v.to(device) for k, v in synthetic_batch(
            qwen_config, images_per_sample=(9, 9), prev_actions=(3, 2), image_grid=(8, 8), prompt_tokens=64
        ).items()}
        batch["next_target_mask"][:] = True
        model.train()
        costs = train_step_costs(model, batch, device, args.runs, {"policy": POLICY_ONLY, "all": ALL_FOUR})
        (policy_time, policy_memory), (all_time, all_memory) = costs["policy"], costs["all"]

        model.eval()
        cut = int((batch["labels"][0] != -100).nonzero()[0])
        prompt = {k: batch[k][:, :cut] for k in ("input_ids", "attention_mask", "mm_token_type_ids")}
        prompt.update(pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"])
        bare = latency(functools.partial(backbone, **prompt, use_cache=False), device, args.runs)
        policy_no_frames = latency(functools.partial(model, **prompt), device, args.runs)
        policy_fused = latency(functools.partial(model, **prompt, images_vggt=batch["images_vggt"]), device, args.runs)
        rows.append((label, policy_time, all_time, policy_memory, all_memory, bare, policy_no_frames, policy_fused))

    print(f"device: {device}  batch: 2 samples x 9 images (16 tokens each), median of {args.runs} runs")
    memory_kind = "peak CUDA MB" if device.type == "cuda" else "saved-for-backward MB"
    header = (
        f"| config | step policy-only ms | step all four ms | overhead % | {memory_kind} policy / all | "
        "inference: bare backbone ms | FutureNav no frames ms | FutureNav + spatial fusion ms |"
    )
    print(header)
    print("|" + "---|" * 8)
    for label, p, a, pm, am, bare, nf, fused in rows:
        print(
            f"| {label} | {p * 1e3:.1f} | {a * 1e3:.1f} | {100 * (a - p) / p:+.1f} | "
            f"{pm / 2**20:.1f} / {am / 2**20:.1f} | {bare * 1e3:.1f} | {nf * 1e3:.1f} | {fused * 1e3:.1f} |"
        )


if __name__ == "__main__":
    main()
