"""Loader v2 on the training device (issue 13, item 6): does a 4-worker loader keep a real-size
FutureNav step fed, with float32 batches and with 8-bit frames made into floats on the device?

    python bench/gpu_loader_feed.py                 # needs CUDA (~5 min on one H100; data cached)
    python bench/gpu_loader_feed.py --tiny          # the same code path on CPU, tiny model and frames

1. ``to_model_inputs`` on the device: a batch of 4 samples x 9 frames (640x480 JPEG) in 8-bit,
   checked bit for bit against the CPU float32 path, and its time (median of 5) beside copying
   the float32 batch to the device.
2. The real-size step (``gpu_train_step.build``: Qwen3-VL-4B + VGGT-1B, random weights, bf16,
   gradient checkpointing, all four objectives), batch 1 x 9 frames, fed by
   ``FutureNavDataset`` + ``make_dataloader`` (4 workers, pinned memory, shared slots) over the
   loader bench's slice (``bench_loader.prepare_small``), ``data.pixel_dtype`` float32 vs uint8:
   step time with the loader against the same step on one batch held on the device, and the share
   of the time spent waiting for data.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_loader import NineFrames, prepare_small, tokenizer_json  # noqa: E402
from gpu_train_step import build  # noqa: E402


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def device_conversion(info: dict, device: torch.device, repeat: int) -> None:
    from fnav_data.torch import FutureNavDataset

    data = {dtype: NineFrames(FutureNavDataset(info["dataset"], str(tokenizer_json()), features="vggt",
                                                vggt_width=644, dtype=dtype, shared_slots=0), info["eligible"])
            for dtype in ("float32", "uint8")}
    idx = list(range(4))
    floats, frames = data["float32"].__getitems__(idx), data["uint8"].__getitems__(idx)
    made = data["uint8"].inner.to_model_inputs(frames, device)
    for key in ("pixel_values", "images_vggt"):
        same = torch.equal(made[key].cpu().view(torch.int32), floats[key].view(torch.int32))
        print(f"{key} on {device} from 8-bit frames equals the CPU float32 path bit for bit: {same}")
    timings = {"to_model_inputs (8-bit frames to the device, floats made there)": [],
               "float32 batch copied to the device": []}
    for _ in range(repeat):
        sync(device)
        t = time.perf_counter()
        data["uint8"].inner.to_model_inputs(frames, device)
        sync(device)
        timings["to_model_inputs (8-bit frames to the device, floats made there)"].append(time.perf_counter() - t)
        t = time.perf_counter()
        {k: v.to(device) for k, v in floats.items()}
        sync(device)
        timings["float32 batch copied to the device"].append(time.perf_counter() - t)
    print("\n| batch of 4 x 9 frames | ms (median) |\n|---|---:|")
    for label, values in timings.items():
        print(f"| {label} | {statistics.median(values) * 1e3:.1f} |")


def fed_steps(info: dict, model, device: torch.device, pixel_dtype: str, steps: int, workers: int) -> dict:
    from fnav_data.torch import FutureNavDataset, make_dataloader

    inner = FutureNavDataset(info["dataset"], str(tokenizer_json()), features="vggt", vggt_width=644,
                             dtype=pixel_dtype)
    loader = make_dataloader(NineFrames(inner, info["eligible"]), batch_size=1, num_workers=workers, seed=0,
                             pin_memory=device.type == "cuda", **({"prefetch_factor": 2} if workers else {}))
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-5, foreach=True)
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=device.type == "cuda")

    def step(batch):
        with autocast:
            output = model(**batch)
        output.loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    it = iter(loader)
    held = inner.to_model_inputs(next(it), device)
    step(held)  # warm-up: kernels, optimizer state
    waits, totals, resident = [], [], []
    for _ in range(steps):
        sync(device)
        t0 = time.perf_counter()
        batch = inner.to_model_inputs(next(it), device)
        t1 = time.perf_counter()
        step(batch)
        sync(device)
        waits.append(t1 - t0)
        totals.append(time.perf_counter() - t0)
    for _ in range(steps):
        sync(device)
        t0 = time.perf_counter()
        step(held)
        sync(device)
        resident.append(time.perf_counter() - t0)
    return {"step": statistics.median(totals), "wait": statistics.median(waits),
            "resident": statistics.median(resident)}


def prepare_tiny(work: Path) -> dict:
    """A few 64x48 episodes with 64-d targets (the tiny model's width), for --tiny."""
    import fnav_data
    from fnav_data import encoders, layouts, synth
    from fnav_data.features import encode_features

    dataset = work / "tiny-ds"
    if not (dataset / "features" / "vggt" / "meta.json").exists():
        fx = synth.write_vlnce(work / "tiny-src", n_episodes=4, size=(64, 48), episode_len=(12, 16), seed=0)
        fnav_data.build_shards([layouts.source_spec("vlnce", fx.episodes_path, frames=fx.frames_root)], dataset,
                               overwrite=True)
        encode_features(dataset, encoders.RandomPatchProjection(dim=64), name="vggt", overwrite=True)
    ds = fnav_data.open_dataset(dataset)
    eligible = [i for i in range(len(ds)) if len(ds.sample(i, frames=False)["frame_ids"]) == 9]
    return {"dataset": str(dataset), "eligible": eligible}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tiny", action="store_true", help="tiny model on CPU (checks the code path)")
    parser.add_argument("--work", default="/tmp/fnav-bench-loader")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--workers", type=int, default=4)
    args = parser.parse_args()
    info = prepare_tiny(Path(args.work)) if args.tiny else prepare_small(Path(args.work))
    model, _, device, _, _ = build(args.tiny, qwen_vocabulary=True)
    model.train()
    print(f"device: {torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'}")
    device_conversion(info, device, repeat=5)
    results = {dtype: fed_steps(info, model, device, dtype, args.steps, args.workers) for dtype in ("float32", "uint8")}
    print(f"\n| data.pixel_dtype | step s with the loader ({args.workers} workers) | of which waiting for data | "
          "step s on a batch held on the device | loader overhead |\n|---|---:|---:|---:|---:|")
    for dtype, r in results.items():
        print(f"| {dtype} | {r['step']:.3f} | {r['wait']:.3f} | {r['resident']:.3f} | "
              f"{100 * (r['step'] - r['resident']) / r['resident']:+.1f}% |")


if __name__ == "__main__":
    main()
