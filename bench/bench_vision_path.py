"""What the batch-wide position ids and the CPU-lean vision modules save in a training step.

On the built-in world's shape (tiny FutureNav of world-cpu.yaml, 8 samples of 17 frames, 64x64
Qwen frames = 4x4 patches, 56x56 VGGT frames), times forward + backward with transformers' own
path (per-sample ``get_rope_index``, per-image ``get_vision_position_ids``, the ``Conv3d`` patch
embedding, one SDPA call per image) against fnav's (``fnav_train.model.positions``,
``fnav_train.model.vision_tower``), interleaved, medians of --runs rounds. The two give the same
losses (tests/train/test_positions.py, test_vision_tower.py); this prints how long each takes.

    /root/.cache/fnav/venv/bin/python bench/bench_vision_path.py [--runs 7] [--history 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionAttention, Qwen3VLVisionPatchEmbed

from fnav_train import FutureNavModel
from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config
from fnav_train.model.vision_tower import BatchedVisionAttention, MatmulPatchEmbed

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "train"))
from tiny_batches import synthetic_batch  # noqa: E402 (test scaffolding, from tests/train)


class Paths:
    """Switches one model between transformers' path and fnav's."""

    def __init__(self, model: FutureNavModel):
        self.model = model
        self.ours = (model.position_ids, model._vision_grid_inputs)

    def transformers(self):
        model, visual = self.model, self.model.model.visual
        visual.patch_embed.__class__ = Qwen3VLVisionPatchEmbed
        for block in visual.blocks:
            block.attn.__class__ = Qwen3VLVisionAttention
        model.position_ids = lambda ids, types, grid, mask: model.model.get_rope_index(
            ids, types, grid, attention_mask=mask)[0]
        model._vision_grid_inputs = lambda grid: {}

    def fnav(self):
        visual = self.model.model.visual
        visual.patch_embed.__class__ = MatmulPatchEmbed
        for block in visual.blocks:
            block.attn.__class__ = BatchedVisionAttention
        self.model.position_ids, self.model._vision_grid_inputs = self.ours


def step_ms(model, batch) -> tuple[float, float]:
    model.zero_grad(set_to_none=True)
    start = time.perf_counter()
    loss = model(**batch).loss
    loss.backward()
    return (time.perf_counter() - start) * 1000, float(loss)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--history", type=int, default=16, help="history frames per sample (+ the current one)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    qwen = tiny_qwen3vl_config(96, 2, 1, patch_size=16)
    model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config(train_vision_tower=True))
    model.train()
    frames = args.history + 1
    batch = synthetic_batch(qwen, images_per_sample=(frames,) * args.batch, actions=(1,) * args.batch,
                            prev_actions=(2,) * args.batch, image_grid=(4, 4), vggt_size=(56, 56))
    paths = Paths(model)
    times: dict[str, list[float]] = {"transformers": [], "fnav": []}
    losses: dict[str, float] = {}
    for round_ in range(args.runs + 1):
        for name in times:
            getattr(paths, name)()
            ms, losses[name] = step_ms(model, batch)
            if round_:  # the first round warms up
                times[name].append(ms)
    base, ours = statistics.median(times["transformers"]), statistics.median(times["fnav"])
    print(f"forward + backward, {args.batch} samples x {frames} frames, {args.threads} thread(s), "
          f"median of {args.runs}")
    print("| path | ms per step | vs transformers |")
    print("|---|---:|---:|")
    print(f"| transformers (per-sample/per-image loops, Conv3d) | {base:.1f} | 1.00 |")
    print(f"| fnav (batch-wide positions, lean vision modules) | {ours:.1f} | {ours / base:.2f} |")
    print(f"losses: {losses['transformers']:.6f} vs {losses['fnav']:.6f}")


if __name__ == "__main__":
    main()
