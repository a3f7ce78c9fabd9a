"""The paper's component ablation, in miniature, in the built-in world (CPU; not CI).

    python bench/bench_world_ablation.py --work /tmp/ablation [--seeds 3] [--steps 300]
        [--episodes 8] [--max-steps 100] [--norms] [--curve 100,200]

The world, shards and frozen random tiny-VGGT feature cache are the learning-signal test's
(fnav_train.learning_world: 6 training houses, 2 held-out ones, 2-5 m paths, 16-frame history),
made once under --work (reused when present). Then, for each row of the
paper's component table (policy only; + inverse; + forward; + generation; all four) and each
seed, a tiny FutureNav is trained from scratch for --steps steps (src-train/configs/world-cpu.yaml,
the objectives switched per row, model.init_seed and data.seed = the seed) and evaluated on the
held-out houses: open loop (every held-out sample, as the learning-signal test: policy accuracy,
inverse-dynamics accuracy overall and on adjacent frames, forward/gen MSE relative to copying
the current frame's feature) and closed loop
(--episodes val_unseen episodes, at most --max-steps actions: SR, SPL, NE). --norms adds the
all-four row with target_norm standardise and whiten. --curve adds the training-efficiency
curve: SR and SPL of policy only vs all four at the given intermediate steps (and --steps),
as curve.png. The reference agents (random, forward-then-stop) are evaluated once, on the
same episodes, and listed under the rows. Prints a table of means ± standard deviations over
the seeds and writes results.json, table.md (and curve.png) into --work. Issue 12's note ran

    python bench/bench_world_ablation.py --work /tmp/abl --seeds 3 --steps 600 --episodes 10 \
        --max-steps 70 --curve 200,400

(about 6 minutes a run on 2 cores; runs, evaluations and episodes already in --work are reused).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORLD_CPU = ROOT / "src-train" / "configs" / "world-cpu.yaml"
ROWS = {
    "policy only": {"inverse": False, "forward": False, "gen": False},
    "+ inverse": {"inverse": True, "forward": False, "gen": False},
    "+ forward": {"inverse": False, "forward": True, "gen": False},
    "+ generation": {"inverse": False, "forward": False, "gen": True},
    "all four": {"inverse": True, "forward": True, "gen": True},
}


def train_and_evaluate(work: Path, prepared, label: str, objectives: dict, seed: int, steps: int,
                       episodes: int, max_steps: int, target_norm: str, curve: list[int],
                       baselines: bool = False) -> dict:
    from fnav_train import cli

    run = work / "runs" / f"{label.replace(' ', '_').replace('+', 'plus')}-{target_norm}-seed{seed}"
    settings = [f"data.datasets=[{prepared.train}]", f"model.spatial_weights={prepared.weights}",
                f"schedule.total_steps={steps}", f"schedule.warmup_steps={min(20, steps // 10)}",
                f"model.init_seed={seed}", f"data.seed={seed}",
                f"model.target_norm={target_norm}", "logging.tensorboard=false", "logging.progress_bar=false",
                f"checkpoint.every={min(curve) if curve else steps}", f"checkpoint.keep_last={len(curve) + 1}",
                *[f"objectives.{name}={str(on).lower()}" for name, on in objectives.items()]]
    started = time.perf_counter()
    if not (run / "checkpoints" / "latest").exists():
        code = cli.main(["train", "--config", str(WORLD_CPU), "--out", str(run),
                         *[part for setting in settings for part in ("--set", setting)]])
        if code != 0:
            raise SystemExit(f"training {run} failed ({code})")
    train_seconds = time.perf_counter() - started
    result = {"label": label, "seed": seed, "target_norm": target_norm, "train_seconds": train_seconds}
    open_loop = run / "eval" / "open_loop.json"
    if not open_loop.exists():
        assert cli.main(["eval", str(run), "--dataset", str(prepared.val_unseen)]) == 0
    results = json.loads(open_loop.read_text())
    result["policy"] = results["policy"]["accuracy"]
    result["policy_majority"] = results["policy"]["majority_baseline"]["accuracy"]
    result["inverse"] = results["inverse"]["accuracy"] if results["inverse"] else None
    adjacent = results.get("inverse_adjacent")
    result["inverse_adjacent"] = adjacent["accuracy"] if adjacent else None
    for head in ("forward", "gen"):
        paired = results[head]["copy_current"] if results.get(head) else None
        result[f"{head}_mse_vs_copy"] = paired["model_mse"] / paired["mse"] if paired else None
    result["closed_loop"] = {}
    for step in sorted({*curve, steps}):
        out = run / "eval" / "closed_loop" / f"step-{step}"
        with_baselines = baselines and step == steps
        if not (out / "summary.json").exists():
            assert cli.main(["eval", str(run), "--step", str(step), "--world", str(prepared.world), "--split",
                             "val_unseen", "--episodes", str(episodes), "--max-steps", str(max_steps),
                             *([] if with_baselines else ["--no-baselines"]), "--maps", "0", "--out", str(out)]) == 0
        summaries = json.loads((out / "summary.json").read_text())
        model, *others = summaries
        result["closed_loop"][step] = _closed_loop_figures(summaries[model])
        if with_baselines:  # the reference agents do not depend on the run: one evaluation serves the table
            result["baselines"] = {name: _closed_loop_figures(summaries[name]) for name in others}
    return result


def _closed_loop_figures(summary: dict) -> dict:
    return {key: summary[key] for key in ("success", "spl", "distance_to_goal", "oracle_success", "ndtw")}


def _spread(values: list[float | None], scale: float = 1.0, digits: int = 3) -> str:
    values = [v * scale for v in values if v is not None]
    if not values:
        return "-"
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def table(results: list[dict], steps: int) -> str:
    header = ["row", "seeds", "policy acc", "majority", "inverse acc", "inverse acc (t-1)", "forward MSE / copy",
              "gen MSE / copy", "SR", "SPL", "NE (m)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["label"], r["target_norm"]), []).append(r)
    norms = ("none", "standardise", "whiten")
    for (label, norm), rows in sorted(groups.items(), key=lambda g: (list(ROWS).index(g[0][0]), norms.index(g[0][1]))):
        name = label if norm == "none" else f"{label}, target_norm {norm}"
        final = [r["closed_loop"][steps] for r in rows]
        lines.append("| " + " | ".join([
            name, str(len(rows)), _spread([r["policy"] for r in rows]), _spread([r["policy_majority"] for r in rows]),
            _spread([r["inverse"] for r in rows]), _spread([r["inverse_adjacent"] for r in rows]),
            _spread([r["forward_mse_vs_copy"] for r in rows]), _spread([r["gen_mse_vs_copy"] for r in rows]),
            _spread([f["success"] for f in final]), _spread([f["spl"] for f in final]),
            _spread([f["distance_to_goal"] for f in final], digits=2),
        ]) + " |")
    for name, figures in next((r["baselines"] for r in results if "baselines" in r), {}).items():
        cells = [f"{name} (reference agent)", "-", *["-"] * 6, f"{figures['success']:.3f}", f"{figures['spl']:.3f}",
                 f"{figures['distance_to_goal']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


CURVE_PANELS = (("success", "SR"), ("spl", "SPL"), ("oracle_success", "OS"), ("distance_to_goal", "NE (m)"))


def plot_curve(results: list[dict], out: Path) -> None:
    """The training-efficiency curve: SR and SPL (the paper's), with OS and NE beside them (they
    still move where no agent stops at the goal), against training steps, mean ± sd over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(CURVE_PANELS), figsize=(13, 3.3))
    for label in ("policy only", "all four"):
        rows = [r for r in results if r["label"] == label and r["target_norm"] == "none"]
        if not rows:
            continue
        steps = sorted({int(s) for r in rows for s in r["closed_loop"]})
        for axis, (key, name) in zip(axes, CURVE_PANELS):
            values = [[r["closed_loop"][s][key] for r in rows if s in r["closed_loop"]] for s in steps]
            means = [statistics.fmean(v) for v in values]
            spread = [statistics.stdev(v) if len(v) > 1 else 0.0 for v in values]
            axis.errorbar(steps, means, yerr=spread, marker="o", capsize=3, label=f"{label} ({len(rows)} seeds)")
            axis.set_xlabel("training steps")
            axis.set_ylabel(name)
    for axis in axes:
        axis.legend(fontsize=7)
        axis.grid(alpha=0.3)
    figure.suptitle("closed loop on held-out houses (mean ± sd over seeds)")
    figure.tight_layout()
    figure.savefig(out, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--norms", action="store_true", help="add the all-four rows with standardise and whiten")
    parser.add_argument("--curve", default="", help="intermediate steps for the efficiency curve, e.g. 100,200")
    parser.add_argument("--table-only", action="store_true",
                        help="print the table (and curve) of the runs in --work/results.json, training nothing")
    args = parser.parse_args()
    curve = [int(s) for s in args.curve.split(",") if s]
    if any(s >= args.steps or s <= 0 for s in curve) or any(args.steps % s for s in curve[:1]):
        raise SystemExit("--curve steps must lie in (0, --steps), and --steps must be a multiple of the first")
    if args.table_only:
        results = json.loads((args.work / "results.json").read_text())
        for result in results:  # JSON keys are strings
            result["closed_loop"] = {int(step): value for step, value in result["closed_loop"].items()}
        print(table(results, args.steps))
        if curve:
            plot_curve(results, args.work / "curve.png")
        return
    args.work.mkdir(parents=True, exist_ok=True)
    from fnav_train.learning_world import prepare_learning_world

    prepared = prepare_learning_world(args.work, whitening=args.norms)
    # The two rows of the efficiency curve first, so a run cut short still has it.
    order = ["policy only", "all four", *[label for label in ROWS if label not in ("policy only", "all four")]]
    jobs = [(label, ROWS[label], "none") for label in order]
    if args.norms:
        jobs += [("all four", ROWS["all four"], norm) for norm in ("standardise", "whiten")]
    results = []
    for label, objectives, norm in jobs:
        for seed in range(args.seeds):
            wants_curve = curve if label in ("policy only", "all four") and norm == "none" else []
            result = train_and_evaluate(args.work, prepared, label, objectives, seed, args.steps, args.episodes,
                                        args.max_steps, norm, wants_curve, baselines=not results)
            results.append(result)
            print(f"[{label}, {norm}, seed {seed}] policy {result['policy']:.3f} inverse {result['inverse']} "
                  f"SR {result['closed_loop'][args.steps]['success']:.2f}", file=sys.stderr)
            (args.work / "results.json").write_text(json.dumps(results, indent=1))
    text = table(results, args.steps)
    (args.work / "table.md").write_text(text + "\n")
    print(text)
    if curve:
        plot_curve(results, args.work / "curve.png")
        print(f"wrote {args.work / 'curve.png'}")


if __name__ == "__main__":
    main()
