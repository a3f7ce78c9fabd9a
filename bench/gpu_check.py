"""The GPU check: what one GPU can show the first time one is at hand, in one run (under 8 minutes
on one H100).

    python bench/gpu_check.py --out gpu-check            # CUDA: Qwen3-VL-4B + VGGT-1B, full depth
    python bench/gpu_check.py --tiny --out gpu-check     # the same code path on CPU, tiny model (< 1 min)

Everything is built the way the recipes train (``futurenav-4b-0k.yaml`` for all four objectives,
``ablation-policy-only.yaml`` for the policy alone): ``init_distributed``, the recipe's model with
random weights held in ``model.dtype`` (float32 master weights; ``FutureNavModel.hold_weights_in``),
``parallelize`` (activation checkpointing, the recipe's strategy), ``build_optimizer``,
``autocast`` (bf16 compute) and ``fnav_train.train.step.optimizer_step``, with
``train.grad_accumulation`` 1 (a step here is one micro-batch and the AdamW update).

1. The real-size step: one sample of 9 frames of 640x480 (the loader's, held in host memory), a
   warm-up step, then ``--steps`` timed steps, policy only and all four; step time, peak memory
   allocated and reserved, beside ``fnav_train.run.plan.plan_run`` for the same recipe, card and
   sequence (its memory at micro-batch 1 and FLOPs per sample). An out-of-memory step is reported,
   not fatal.
2. The loader feeding it: a dataset the script builds (``fnav_data.synthetic`` episodes of 640x480
   JPEGs, sharded, a random 2048-d target cache), read through the run's ``DataStream`` (the
   recipe's workers, pinned memory) with ``data.pixel_dtype`` uint8 and bfloat16: samples/s of
   the loader alone (each batch made into the model's inputs on the device) and of the loader
   feeding ``optimizer_step``, beside the held batch's step; and whether the uint8 path's inputs
   made on the device equal the CPU float32 path's bit for bit.
3. The agent at real size: ``FutureNavAgent`` on a random model in bfloat16 (how an export
   serves), one episode with ``act`` and ``--agent-episodes`` side by side with ``act_batch``, the
   generated episodes' frames; ms per step. Random weights never say an action, so greedy decoding
   runs its full 24 new tokens each step (a trained model stops after its action's few).

Writes ``OUT/gpu_check.md`` (the table) and ``OUT/gpu_check.json`` (every figure); the dataset is
kept under ``OUT/data`` (``--work`` elsewhere) and reused.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_loader import tokenizer_json  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "src-train" / "configs"
RECIPES = {"policy only": "ablation-policy-only.yaml", "all four": "futurenav-4b-0k.yaml"}
PIXEL_DTYPES = ("uint8", "bfloat16")
#: The recipes' history (max_history 8) and the current frame.
FRAMES_PER_SAMPLE = 9
GIB = 1024**3


@dataclass(frozen=True)
class Scale:
    """What ``--tiny`` changes: the model, the frames and the target width; nothing else."""

    frame: tuple[int, int]  # (width, height) of the generated frames
    feature_dim: int  # the spatial encoder's feature width (the target cache's)
    episodes: int
    episode_steps: int
    overrides: tuple[str, ...]  # on top of the recipe


REAL = Scale(frame=(640, 480), feature_dim=2048, episodes=12, episode_steps=40, overrides=())
TINY = Scale(frame=(64, 64), feature_dim=64, episodes=4, episode_steps=14, overrides=(
    "model.kind=tiny", "model.merger_hidden_dim=64", "data.min_pixels=4096", "data.max_pixels=4096",
    "data.vggt_width=56", "data.num_workers=2", "model.spatial_weights=null"))


# ------------------------------------------------------------------------------------ set-up
def build_dataset(work: Path, scale: Scale) -> tuple[Path, object]:
    """Generated R2R-CE episodes (JPEG frames), sharded, with a random target cache named ``vggt``
    (the recipes' ``data.features``); kept under ``work`` and reused when its parameters match."""
    import fnav_data
    from fnav_data import synthetic
    from fnav_data.features import encode_features, encoders
    from fnav_data.conventions import source_spec

    params = {"frame": list(scale.frame), "feature_dim": scale.feature_dim, "episodes": scale.episodes,
              "episode_steps": scale.episode_steps, "fnav_data": fnav_data.__version__}
    marker, dataset = work / "done.json", work / "ds"
    steps = (scale.episode_steps, scale.episode_steps)
    fx = synthetic.write_vlnce(work / "src", n_episodes=scale.episodes, size=scale.frame, episode_len=steps, seed=0)
    if not (marker.exists() and json.loads(marker.read_text()) == params):
        fnav_data.build_shards([source_spec("vlnce", fx.episodes_path, gt=fx.gt_path, frames=fx.frames_root)],
                               dataset, overwrite=True)
        encode_features(dataset, encoders.RandomPatchProjection(dim=scale.feature_dim), name="vggt", overwrite=True)
        marker.write_text(json.dumps(params))
    return dataset, fx


def recipe_config(name: str, scale: Scale, dataset: Path, device: torch.device, *extra: str):
    from fnav_train.run.loading import load_run_config

    overrides = [f"data.datasets=[{dataset}]", f"data.tokenizer={tokenizer_json()}", f"train.device={device.type}",
                 "train.grad_accumulation=1", *scale.overrides, *extra]
    return load_run_config(CONFIGS / RECIPES[name], overrides)


def resolved_run(config):
    """The recipe's run, resolved with the real Qwen3 tokenizer (no run directory)."""
    from fnav_train.run.resolved import resolve_run

    return resolve_run(config, None, tokenizer_file=str(tokenizer_json()))


def random_model(run, device: torch.device, dtype: torch.dtype | None = None):
    """The recipe's model with random weights, held in ``dtype`` (default ``model.dtype``): a tiny
    recipe through ``build_model`` itself; a Qwen3-VL one from the built-in 4B shapes (the plan's),
    made on ``device`` (5.5B parameters initialise in seconds there, minutes on the CPU)."""
    from fnav_train.model.futurenav import FutureNavModel
    from fnav_train.model.presets import qwen3vl_4b_config
    from fnav_train.run.model import build_model, weights_dtype

    config = run.config
    dtype = weights_dtype(config) if dtype is None else dtype
    if config.model.kind == "tiny":
        model = build_model(run)
    else:
        torch.manual_seed(config.model.init_seed)
        with torch.device(device):
            model = FutureNavModel.from_qwen_config(qwen3vl_4b_config(), run.futurenav)
    model.hold_weights_in(dtype)
    return model


class HeldBatch:
    """A data stream that gives one batch of ``dataset`` (sample ``index``) again and again (the
    step without the loader); the model's inputs are made as the dataset makes them."""

    def __init__(self, dataset, index: int):
        self.dataset, self.index = dataset, index
        self.batch = dataset.__getitems__([index])

    def next_batch(self):
        return self.batch, [self.index]

    def to_model_inputs(self, batch: dict, device) -> dict:
        return self.dataset.to_model_inputs(batch, device)

    def state(self) -> dict:
        return {}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def memory(device: torch.device) -> dict:
    if device.type != "cuda":
        return {}
    return {"peak_allocated_gib": torch.cuda.max_memory_allocated(device) / GIB,
            "peak_reserved_gib": torch.cuda.max_memory_reserved(device) / GIB}


def release(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def timed_steps(state, module, config, context, precision, steps: int) -> dict:
    """A warm-up step (kernels, AdamW's state), then ``steps`` timed ones; an out-of-memory step ends
    the run with what was measured until then."""
    from fnav_train.train.step import optimizer_step

    device = context.device
    times, losses = [], {}
    for step in range(steps + 1):
        sync(device)
        start = time.perf_counter()
        try:
            result = optimizer_step(state, module, config, context, precision)
            sync(device)
        except torch.OutOfMemoryError as error:
            state.optimizer.zero_grad(set_to_none=True)
            first_line = str(error).splitlines()[0]
            return {"times": times, "out_of_memory": f"step {step} ({'warm-up' if step == 0 else 'timed'}): "
                    f"{first_line}", **memory(device)}
        if step:
            times.append(time.perf_counter() - start)
        losses = {name: float(value) for name, value in result.loss_sums.items()}
    return {"times": times, "step_s": statistics.median(times) if times else math.nan, "losses": losses,
            **memory(device)}


# -------------------------------------------------------------------------------- the parts
def plan_of(config, device: torch.device, frame: tuple[int, int], text_tokens: int) -> dict:
    """``fnav-train plan``'s figures for ``config`` on this card, for this sample's frame size and text."""
    from fnav_train.run.plan import plan_run

    card = torch.cuda.get_device_properties(device).total_memory / GIB if device.type == "cuda" else 80.0
    plan = plan_run(config, gpus=1, gpu_memory_gib=card, frame=frame, text_tokens=text_tokens)
    return {"total_gib": plan.at_micro_batch / GIB, "static_gib": plan.static / GIB,
            "activations_gib": plan.activations_per_sample / GIB, "sequence_tokens": plan.sequence_tokens,
            "largest_micro_batch": plan.largest_micro_batch, "flops_per_sample": plan.flops_per_sample,
            "card_gib": card, "shapes": plan.shapes}


def loader_alone(stream, device: torch.device, batches: int) -> dict:
    """Samples/s of the run's data stream, each batch made into the model's inputs on ``device``
    (the uint8 path resamples there); the first batch (workers starting) is not timed."""
    stream.next_batch()
    samples = images = 0
    start = time.perf_counter()
    for _ in range(batches):
        batch, indices = stream.next_batch()
        images += int(batch["image_grid_thw"].shape[0])
        stream.to_model_inputs(batch, device)
        samples += len(indices)
    sync(device)
    seconds = time.perf_counter() - start
    return {"samples_per_s": samples / seconds, "frames_per_sample": images / samples}


def device_inputs(config, dataset: Path, index: int, device: torch.device) -> dict:
    """The uint8 path's inputs made on ``device`` against the CPU float32 path's, for one sample:
    equal bit for bit on the CPU (tests/test_model_inputs.py); what the device's kernels give."""
    from fnav_train.train.data import training_dataset

    run = resolved_run(config)
    made = {dtype: training_dataset(run, str(dataset), dtype=dtype, shared_slots=0) for dtype in ("float32", "uint8")}
    floats = made["float32"].to_model_inputs(made["float32"].__getitems__([index]), "cpu")
    frames = made["uint8"].to_model_inputs(made["uint8"].__getitems__([index]), device)
    found = {}
    for key in ("pixel_values", "images_vggt"):
        ours, reference = frames[key].cpu().float(), floats[key].float()
        found[key] = {"bit_identical": bool(torch.equal(ours.view(torch.int32), reference.view(torch.int32))),
                      "max_abs_diff": float((ours - reference).abs().max())}
    return found


def step_part(name: str, scale: Scale, dataset: Path, context, held: HeldBatch, args, results: dict) -> None:
    """Part 1 for recipe ``name``; for all four, part 2 on the same model."""
    from fnav_train.run.model import autocast
    from fnav_train.train.data import DataStream
    from fnav_train.train.optim import build_optimizer, build_schedule
    from fnav_train.train.parallel import parallelize
    from fnav_train.train.state import TrainingState

    device = context.device
    config = recipe_config(name, scale, dataset, device)
    batch = held.batch
    text_tokens = int(batch["attention_mask"].sum()) - sum(
        int(t * h * w) // 4 + 2 for t, h, w in batch["image_grid_thw"].tolist())
    release(device)
    start = time.perf_counter()
    model = random_model(resolved_run(config), device)
    module = parallelize(model, config, context)
    model.train()
    optimizer = build_optimizer(model, config)
    state = TrainingState(config, Path(args.out) / "run", context, {}, model, optimizer,
                          build_schedule(optimizer, config), held)
    built_s = time.perf_counter() - start
    precision = autocast(config, device)
    measured = timed_steps(state, module, config, context, precision, args.steps)
    if measured.get("out_of_memory"):
        # build_optimizer's foreach AdamW makes sqrt(v) for every tensor at once (the trained
        # parameters' size again); one tensor at a time shows what the rest of the step needs.
        for group in optimizer.param_groups:
            group["foreach"] = False
        release(device)
        measured["per_tensor_adamw"] = timed_steps(state, module, config, context, precision, args.steps)
    results["step"][name] = {**measured, "built_s": built_s, "tokens": int(batch["attention_mask"].sum()),
                             "plan": plan_of(config, device, scale.frame, text_tokens),
                             "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad)}
    print(f"[gpu_check] step, {name}: {measured.get('step_s', math.nan):.3f} s "
          f"{measured.get('out_of_memory', '')}", file=sys.stderr, flush=True)
    if name == "all four":
        results["device_inputs"] = device_inputs(config, dataset, held.index, device)
        for pixel_dtype in PIXEL_DTYPES:
            fed_config = recipe_config(name, scale, dataset, device, f"data.pixel_dtype={pixel_dtype}")
            stream = DataStream(resolved_run(fed_config), context)
            alone = loader_alone(stream, device, args.loader_batches)
            state.stream = stream
            fed = timed_steps(state, module, fed_config, context, precision, args.fed_steps)
            fed_s = fed.get("step_s", math.nan)
            results["loader"][pixel_dtype] = {**alone, "fed_step_s": fed_s,
                                              "fed_samples_per_s": fed_config.data.batch_size / fed_s,
                                              "out_of_memory": fed.get("out_of_memory")}
            print(f"[gpu_check] loader {pixel_dtype}: {alone['samples_per_s']:.1f} samples/s alone, "
                  f"{results['loader'][pixel_dtype]['fed_samples_per_s']:.2f} fed", file=sys.stderr, flush=True)
            del stream
            state.stream = None
    del state, optimizer, module, model
    release(device)
    if device.type == "cuda":  # what the next part starts with: a leak here would show as its OOM
        results["step"][name]["left_allocated_gib"] = torch.cuda.memory_allocated(device) / GIB


def agent_part(scale: Scale, dataset: Path, fx, device: torch.device, args, results: dict) -> None:
    """Part 3: one episode through ``act``, then ``--agent-episodes`` through ``act_batch``."""
    from fnav_data.pixels import decode_rgb
    from fnav_train.serve.agent import run_agent

    config = recipe_config("all four", scale, dataset, device)
    serving = torch.bfloat16 if device.type == "cuda" else torch.float32
    run = resolved_run(config)
    model = random_model(run, device, dtype=serving).to(device)
    agent = run_agent(model, run, device=device)
    episode_id = fx.episode_ids[0]
    frames = [decode_rgb(Path(path).read_bytes()) for path in fx.frames[episode_id]][: args.agent_steps]
    instruction = fx.instructions[episode_id]

    def per_step(act) -> list[float]:
        times = []
        for rgb in frames:
            sync(device)
            start = time.perf_counter()
            act(rgb)
            sync(device)
            times.append(time.perf_counter() - start)
        return times

    agent.reset(instruction)
    one = per_step(agent.act)
    new_tokens = [len(agent.chat.tokenizer.encode(text, add_special_tokens=False).ids) for text in agent.texts]
    episodes = [agent.start(instruction) for _ in range(args.agent_episodes)]
    batched = per_step(lambda rgb: agent.act_batch(episodes, [rgb] * len(episodes)))
    results["agent"] = {
        "dtype": str(serving).removeprefix("torch."), "steps": len(frames), "episodes": args.agent_episodes,
        "first_step_ms": one[0] * 1e3, "step_ms": statistics.median(one[1:]) * 1e3,
        "step_p90_ms": sorted(one[1:])[int(0.9 * (len(one) - 2))] * 1e3,
        "batched_step_ms": statistics.median(batched[1:]) * 1e3,
        "batched_episode_steps_per_s": args.agent_episodes / statistics.median(batched[1:]),
        "new_tokens_per_step": statistics.mean(new_tokens),
        **memory(device)}
    print(f"[gpu_check] agent: {results['agent']['step_ms']:.0f} ms a step", file=sys.stderr, flush=True)


# -------------------------------------------------------------------------------- the table
def _gib(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.1f} GiB" if value >= 1 else f"{value * 1024:.1f} MiB"


def _count(n: float) -> str:
    return f"{n / 1e9:.2f}B" if n >= 1e9 else f"{n / 1e6:.1f}M"


def _flops_rate(flops_per_s: float) -> str:
    if math.isnan(flops_per_s):
        return "-"
    return f"{flops_per_s / 1e12:.0f} TFLOP/s" if flops_per_s >= 1e12 else f"{flops_per_s / 1e9:.1f} GFLOP/s"


def _step_s(step: dict) -> float:
    """The held batch's step time: the recipe's, or with AdamW per tensor where that ran out of memory."""
    if step.get("out_of_memory"):
        return step.get("per_tensor_adamw", {}).get("step_s", math.nan)
    return step.get("step_s", math.nan)


def table(results: dict) -> str:
    steps, loader, agent = results["step"], results["loader"], results["agent"]
    on_cpu = results["tiny"]
    lines = [f"GPU check on {results['device']} (torch {results['torch']}, {results['when']}); "
             f"{'the tiny model on the CPU' if on_cpu else 'Qwen3-VL-4B + VGGT-1B at full depth, random weights'}; "
             f"frames {results['frame'][0]}x{results['frame'][1]}, {FRAMES_PER_SAMPLE} a sample; the recipes' "
             "precision (float32 master weights, bf16 compute), activation checkpointing and strategy, "
             "one micro-batch a step", "", "| part | setting | measured | beside it |", "|---|---|---|---|"]
    for name, step in steps.items():
        plan = step["plan"]
        peak = "no device memory on the CPU" if on_cpu else (
            f"peak {_gib(step.get('peak_allocated_gib'))} allocated, {_gib(step.get('peak_reserved_gib'))} reserved")
        measured = f"{step.get('step_s', math.nan):.3f} s a step; {peak}"
        if step.get("out_of_memory"):
            measured = f"out of memory at {step['out_of_memory']}; {peak}"
        rate = plan["flops_per_sample"] / _step_s(step)
        fallback = step.get("per_tensor_adamw")
        if fallback:
            again = (f"out of memory again at {fallback['out_of_memory']}" if fallback.get("out_of_memory") else
                     f"{fallback['step_s']:.3f} s a step, peak {_gib(fallback.get('peak_allocated_gib'))} allocated, "
                     f"{_gib(fallback.get('peak_reserved_gib'))} reserved")
            measured += f"; with AdamW one tensor at a time (foreach off): {again}"
        lines.append(f"| step | {name} ({_count(step['trainable_parameters'])} trained) | {measured} | plan: "
                     f"{_gib(plan['total_gib'])} at micro-batch 1 ({_gib(plan['static_gib'])} static + "
                     f"{_gib(plan['activations_gib'])} activations, {plan['sequence_tokens']} tokens), largest "
                     f"{plan['largest_micro_batch']} on {_gib(plan['card_gib'])}; {_flops_rate(rate)} by its FLOPs |")
    held = _step_s(steps.get("all four", {}))
    for dtype, row in loader.items():
        lines.append(f"| loader alone | pixel_dtype {dtype} | {row['samples_per_s']:.1f} samples/s "
                     f"({row['frames_per_sample']:.1f} frames a sample) | made into the model's inputs on the device |")
    for dtype, row in loader.items():
        oom = f"; out of memory at {row['out_of_memory']}" if row.get("out_of_memory") else ""
        lines.append(f"| loader + step | pixel_dtype {dtype} | {row['fed_samples_per_s']:.2f} samples/s{oom} | "
                     f"the held batch's step: {1 / held:.2f} samples/s |")
    for key, row in results.get("device_inputs", {}).items():
        same = "bit-identical" if row["bit_identical"] else f"differ, at most {row['max_abs_diff']:.3g}"
        lines.append(f"| uint8 frames made into inputs on the device | {key} | {same} | the CPU float32 path's |")
    if agent:
        lines.append(f"| agent | one episode, act ({agent['dtype']}) | {agent['step_ms']:.0f} ms a step (p90 "
                     f"{agent['step_p90_ms']:.0f}; the first {agent['first_step_ms']:.0f}) | {agent['steps']} "
                     f"steps; ~{agent['new_tokens_per_step']:.0f} answer tokens a step (random weights) |")
        lines.append(f"| agent | {agent['episodes']} episodes, act_batch | {agent['batched_step_ms']:.0f} ms a step, "
                     f"{agent['batched_episode_steps_per_s']:.1f} episode-steps/s | "
                     f"{'-' if on_cpu else 'peak ' + _gib(agent.get('peak_allocated_gib'))} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--out", required=True, help="where gpu_check.md and gpu_check.json go")
    parser.add_argument("--tiny", action="store_true", help="the tiny model on the CPU (checks the code path)")
    parser.add_argument("--work", help="the generated dataset (default OUT/data)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps on the held batch (after a warm-up)")
    parser.add_argument("--loader-batches", type=int, default=32, help="batches timed of the loader alone")
    parser.add_argument("--fed-steps", type=int, default=6, help="timed steps fed by the loader")
    parser.add_argument("--agent-steps", type=int, default=12, help="frames of the agent's episode")
    parser.add_argument("--agent-episodes", type=int, default=8, help="episodes side by side in act_batch")
    args = parser.parse_args(argv)
    if not args.tiny and not torch.cuda.is_available():
        print("gpu_check: no CUDA device; --tiny runs the same code path on the CPU", file=sys.stderr)
        return 2
    started = time.perf_counter()
    scale = TINY if args.tiny else REAL
    device = torch.device("cpu") if args.tiny else torch.device("cuda", 0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dataset, fx = build_dataset(Path(args.work) if args.work else out / "data", scale)

    from fnav_train.train.data import training_dataset
    from fnav_train.train.distributed import init_distributed

    config = recipe_config("all four", scale, dataset, device)
    data = training_dataset(resolved_run(config), str(dataset), shared_slots=0)
    index = next(i for i in range(len(data.data))
                 if len(data.data.sample(i, frames=False)["frame_ids"]) == FRAMES_PER_SAMPLE)
    results = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
               "torch": torch.__version__, "when": time.strftime("%Y-%m-%d"), "tiny": args.tiny,
               "frame": list(scale.frame), "step": {}, "loader": {}, "agent": {}}
    context = init_distributed(config)
    try:
        for name in RECIPES:
            step_part(name, scale, dataset, context, HeldBatch(data, index), args, results)
        agent_part(scale, dataset, fx, device, args, results)
        release(device)
    finally:
        context.close()
    results["seconds"] = time.perf_counter() - started
    text = table(results) + f"\n\n({results['seconds']:.0f} s in all)\n"
    (out / "gpu_check.md").write_text(text)
    (out / "gpu_check.json").write_text(json.dumps(results, indent=2, default=str))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
