"""The paper's component ablation, in miniature, in the built-in world (CPU; not CI).

    python bench/bench_world_ablation.py --work /tmp/ablation [--seeds 3] [--episodes 100]
        [--rows all] [--dagger-seeds 1] [--out bench/results/world_ablation] [--table-only]

The world, shards and frozen random tiny-VGGT feature cache are the demo's
(``tests/train/learning_world.py``'s ``prepare_learning_world``: ``fnav-data synth-world``'s defaults), made
once under --work. The recipe is the demo's, ``src-train/configs/world-cpu.yaml``, with STOP's class
weight held at 8 (:data:`ABLATION_SETTINGS`), with the
objectives switched per row and ``model.init_seed`` = ``data.seed`` = the seed:

* ``policy only``, ``all four``: --seeds seeds each, with the training-efficiency curve (the
  closed loop at every checkpoint, ``checkpoint.every`` of the recipe);
* ``+ inverse``, ``+ forward``, ``+ generation``: one seed each (seed 0);
* ``all four + DAgger``: one DAgger round (``fnav-train dagger``, the recipe's steps again on the
  expert data and the rollouts) from the all-four run of each of the first --dagger-seeds seeds,
  and its control ``all four, same steps``: the same steps from the same checkpoint on the expert
  data alone, so the two differ only in the DAgger data.

Each run is evaluated on the first --episodes ``val_unseen`` episodes (held-out houses): closed
loop (SR, SPL, nDTW, OS, NE) with instructions as given and shuffled across episodes, and open
loop on every held-out sample (policy accuracy and recall per action, inverse-dynamics accuracy,
forward/gen MSE relative to copying the current frame). A row's figures are the mean over its
seeds with the 95% bootstrap interval over all its episodes (every seed's episodes pooled).
The reference agents are evaluated once on the same episodes.

Every run's result is kept in --work (``results/*.json``), so the bench resumes and can be filled
in over several sittings; ``--table-only`` writes the table and curve from what is there.
Writes ``table.md``, ``results.json`` and ``curve.png`` to --out, and the runs' report
(``fnav-train report``) to ``--work/report/index.html``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "train"))  # learning_world: the test scaffolding
WORLD_CPU = ROOT / "src-train" / "configs" / "world-cpu.yaml"
ROWS = {
    "policy only": {"inverse": False, "forward": False, "gen": False},
    "+ inverse": {"inverse": True, "forward": False, "gen": False},
    "+ forward": {"inverse": False, "forward": True, "gen": False},
    "+ generation": {"inverse": False, "forward": False, "gen": True},
    "all four": {"inverse": True, "forward": True, "gen": True},
}
DAGGER_ROW, CONTROL_ROW = "all four + DAgger", "all four, same steps"
ORDER = ["policy only", "+ inverse", "+ forward", "+ generation", "all four", CONTROL_ROW, DAGGER_ROW]
CURVE_ROWS = ("policy only", "all four")
#: Held fixed for every row, kept and future, so that the rows compare: the recipe's STOP weight
#: when the ablation ran (8; the demo's is now 12, which brought STOP recall over 0.5, issue 25).
ABLATION_SETTINGS = ["objectives.policy_class_weights=[8.0,1.0,1.5,1.5]"]
#: Episodes per run shown as cards in the report (its tables cover every episode).
REPORT_CARDS = 24


def _slug(label: str, seed: int) -> str:
    return f"{label.replace(' ', '_').replace('+', 'plus').replace(',', '')}-seed{seed}"


def _cli(*args: str) -> None:
    from fnav_train import cli

    code = cli.main(list(args))
    if code != 0:
        raise SystemExit(f"fnav-train {' '.join(args[:2])} failed ({code})")


def _closed_loop(run: Path, prepared, out: Path, episodes: int, max_steps: int, *, step: int,
                 shuffled: bool = False, baselines: bool = False) -> dict:
    """The run's summary (and the reference agents', when asked) and its per-episode figures."""
    summary_file = out / "summary.json"
    if not summary_file.exists():
        _cli("eval", str(run), "--step", str(step), "--world", str(prepared.world), "--split",
             "val_unseen", "--episodes", str(episodes), "--max-steps", str(max_steps), "--maps", "0", "--out",
             str(out), *([] if baselines else ["--no-baselines"]), *(["--shuffle-instructions"] if shuffled else []))
    summaries = json.loads(summary_file.read_text())
    if f"FutureNav step {step}" not in summaries:
        raise SystemExit(f"{out} holds the evaluation of another checkpoint than step {step}: remove it")
    result = {}
    for label, summary in summaries.items():
        directory = out / label.replace(" ", "-")
        per_episode = [json.loads(p.read_text())["metrics"] for p in sorted(directory.glob("[0-9]*.json"))]
        result[label] = {**{k: summary[k] for k in ("episodes", "success", "spl", "ndtw", "oracle_success",
                                                     "distance_to_goal")},
                         "per_episode": {k: [m[k] for m in per_episode] for k in ("success", "spl", "ndtw")}}
    return result


def _open_loop(run: Path, prepared, step: int) -> dict:
    out = run / "eval" / "open_loop.json"
    if not out.exists() or json.loads(out.read_text())["step"] != step:
        _cli("eval", str(run), "--step", str(step), "--dataset", str(prepared.val_unseen), "--batch-size", "32")
    results = json.loads(out.read_text())
    figures = {"policy": results["policy"]["accuracy"], "majority": results["policy"]["majority_baseline"]["accuracy"],
               "recall": {name: c["accuracy"] for name, c in results["policy"]["per_class"].items()},
               "inverse": results["inverse"]["accuracy"] if results.get("inverse") else None}
    for head in ("forward", "gen"):
        paired = results[head]["copy_current"] if results.get(head) else None
        figures[f"{head}_mse_vs_copy"] = paired["model_mse"] / paired["mse"] if paired else None
    return figures


def _train(run: Path, settings: list[str], config: Path = WORLD_CPU) -> float:
    """Trains ``run`` to its schedule's end: anew, or on from its newest checkpoint (a run stopped
    part-way is continued, never taken for finished; a finished one returns at once)."""
    started = time.perf_counter()
    if (run / "config.yaml").exists():
        _cli("resume", str(run))
    else:
        _cli("train", "--config", str(config), "--out", str(run),
             *[part for setting in settings for part in ("--set", setting)])
    return time.perf_counter() - started


def _objectives(label: str) -> list[str]:
    return [f"objectives.{name}={str(on).lower()}" for name, on in ROWS[label].items()]


def run_row(work: Path, prepared, label: str, seed: int, args, recipe) -> dict:
    """Trains (or reuses) one run and evaluates it; the result is kept in work/results/."""
    kept = work / "results" / f"{_slug(label, seed)}.json"
    if kept.exists():
        return json.loads(kept.read_text())
    base = [*ABLATION_SETTINGS, f"data.datasets=[{prepared.train}]", f"model.spatial_weights={prepared.weights}",
            f"model.init_seed={seed}", f"data.seed={seed}", "logging.tensorboard=false", "logging.progress_bar=false",
            f"checkpoint.keep_last={recipe.schedule.total_steps // recipe.checkpoint.every + 1}"]
    steps = recipe.schedule.total_steps
    if label in ROWS:
        run = work / "runs" / _slug(label, seed)
        seconds = _train(run, base + _objectives(label))
    else:  # the DAgger round and its control, from the all-four run of this seed
        parent = work / "runs" / _slug("all four", seed)
        run_row(work, prepared, "all four", seed, args, recipe)
        # A kept result whose run directory is gone (a cleared --work/runs) retrains it: deterministic.
        _train(parent, base + _objectives("all four"))
        started = time.perf_counter()
        if label == DAGGER_ROW:
            _cli("dagger", str(parent), "--world", str(prepared.world), "--rounds", "1", "--steps", str(steps))
            run = parent / "dagger" / "round-1" / "run"
        else:
            run = work / "runs" / _slug(label, seed)
            _train(run, [f"model.init_checkpoint={parent / 'checkpoints' / f'step-{steps:07d}'}",
                         f"data.tokenizer={parent / 'tokenizer.json'}", f"schedule.total_steps={steps}"],
                   config=parent / "config.yaml")
        seconds = time.perf_counter() - started
    result = {"label": label, "seed": seed, "run": str(run), "train_seconds": seconds, "steps": steps,
              "open_loop": _open_loop(run, prepared, steps)}
    evaluations = run / "eval" / "closed_loop"
    result["closed_loop"] = _closed_loop(run, prepared, evaluations / f"bench-{args.episodes}", args.episodes,
                                         args.max_steps, step=steps)
    result["shuffled"] = _closed_loop(run, prepared, evaluations / f"bench-{args.episodes}-shuffled",
                                      args.episodes, args.max_steps, step=steps, shuffled=True)
    if label in CURVE_ROWS:
        result["curve"] = {}
        for step in range(recipe.checkpoint.every, steps, recipe.checkpoint.every):
            figures = _closed_loop(run, prepared, evaluations / f"bench-{args.episodes}-step{step}", args.episodes,
                                   args.max_steps, step=step)
            result["curve"][step] = next(iter(figures.values()))
        result["curve"][steps] = next(iter(result["closed_loop"].values()))
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_text(json.dumps(result, indent=1))
    return result


def _interval(values: list[float]) -> str:
    from fnav_train.evaluate.metrics import bootstrap_interval

    low, high = bootstrap_interval(values)
    return f"{100 * low:.1f}-{100 * high:.1f}"


def table(results: list[dict], baselines: dict) -> str:
    header = ["row", "seeds", "SR (%)", "SR 95% CI", "SPL (%)", "SPL 95% CI", "nDTW (%)", "nDTW 95% CI",
              "SR shuffled (%)", "policy acc", "recall S/F/L/R", "inverse acc", "fwd MSE/copy", "gen MSE/copy"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    groups: dict[str, list[dict]] = {}
    for result in results:
        groups.setdefault(result["label"], []).append(result)

    def mean(values, scale=1.0, digits=1):
        values = [v for v in values if v is not None]
        return "-" if not values else f"{statistics.fmean(values) * scale:.{digits}f}"

    for label in [label for label in ORDER if label in groups]:
        rows = groups[label]
        final = [next(iter(r["closed_loop"].values())) for r in rows]
        shuffled = [next(iter(r["shuffled"].values())) for r in rows]
        pooled = {k: [v for f in final for v in f["per_episode"][k]] for k in ("success", "spl", "ndtw")}
        recall = "/".join(mean([r["open_loop"]["recall"][name] for r in rows], digits=2)
                          for name in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"))
        lines.append("| " + " | ".join([
            label, str(len(rows)),
            mean([f["success"] for f in final], 100), _interval(pooled["success"]),
            mean([f["spl"] for f in final], 100), _interval(pooled["spl"]),
            mean([f["ndtw"] for f in final], 100), _interval(pooled["ndtw"]),
            mean([s["success"] for s in shuffled], 100), mean([r["open_loop"]["policy"] for r in rows], digits=3),
            recall, mean([r["open_loop"]["inverse"] for r in rows], digits=3),
            mean([r["open_loop"]["forward_mse_vs_copy"] for r in rows], digits=3),
            mean([r["open_loop"]["gen_mse_vs_copy"] for r in rows], digits=3),
        ]) + " |")
    for label, figures in baselines.items():
        per = figures["per_episode"]
        lines.append("| " + " | ".join([
            f"{label} (reference agent)", "-", f"{100 * figures['success']:.1f}", _interval(per["success"]),
            f"{100 * figures['spl']:.1f}", _interval(per["spl"]), f"{100 * figures['ndtw']:.1f}",
            _interval(per["ndtw"]), *["-"] * 6]) + " |")
    lines += _dagger_difference(groups)
    return "\n".join(lines)


def _dagger_difference(groups: dict[str, list[dict]]) -> list[str]:
    """The DAgger round's effect: its SR minus its control's, paired over the same episodes of
    the same seeds (the 95% bootstrap interval of the per-episode differences)."""
    from fnav_train.evaluate.metrics import bootstrap_interval

    controls = {r["seed"]: r for r in groups.get(CONTROL_ROW, [])}
    differences, seeds = [], []
    for dagger in groups.get(DAGGER_ROW, []):
        control = controls.get(dagger["seed"])
        if control is None:
            continue
        ours, theirs = (next(iter(r["closed_loop"].values()))["per_episode"]["success"] for r in (dagger, control))
        differences += [a - b for a, b in zip(ours, theirs, strict=True)]
        seeds.append(dagger["seed"])
    if not differences:
        return []
    low, high = bootstrap_interval(differences)
    mean = statistics.fmean(differences)
    return ["", f"{DAGGER_ROW} minus {CONTROL_ROW}, paired over the same {len(differences)} episodes "
                f"(seeds {', '.join(map(str, seeds))}): SR {100 * mean:+.1f} points, 95% CI "
                f"{100 * low:+.1f} to {100 * high:+.1f}"]


def plot_curve(results: list[dict], out: Path) -> None:
    """SR and SPL on the held-out episodes against training steps, policy only vs all four (mean
    over seeds, the bars their spread)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for label in CURVE_ROWS:
        rows = [r for r in results if r["label"] == label and "curve" in r]
        if not rows:
            continue
        steps = sorted({int(s) for r in rows for s in r["curve"]})
        for axis, (key, name) in zip(axes, (("success", "SR (%)"), ("spl", "SPL (%)"))):
            values = [[100 * r["curve"][str(s) if str(s) in r["curve"] else s][key] for r in rows] for s in steps]
            means = [statistics.fmean(v) for v in values]
            spread = [statistics.stdev(v) if len(v) > 1 else 0.0 for v in values]
            axis.errorbar(steps, means, yerr=spread, marker="o", capsize=3, label=f"{label} ({len(rows)} seeds)")
            axis.set_xlabel("training steps")
            axis.set_ylabel(name)
            axis.grid(alpha=0.3)
            axis.legend(fontsize=8)
    episodes = next(iter(rows[0]["closed_loop"].values()))["episodes"] if rows else 0
    figure.suptitle(f"closed loop on {episodes} held-out-house episodes (mean ± sd over seeds)")
    figure.tight_layout()
    figure.savefig(out, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "world_ablation")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--dagger-seeds", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--rows", default="all", help="';'-separated rows to run (a label may hold a comma; "
                        "default all): " + "; ".join(ORDER))
    parser.add_argument("--table-only", action="store_true", help="write the table and curve of what --work holds")
    args = parser.parse_args()
    from learning_world import prepare_learning_world
    from fnav_train.run.loading import load_run_config

    args.work.mkdir(parents=True, exist_ok=True)
    prepared = prepare_learning_world(args.work)
    recipe = load_run_config(WORLD_CPU, [f"data.datasets=[{prepared.train}]"])
    wanted = ORDER if args.rows == "all" else [row.strip() for row in args.rows.split(";")]
    unknown = [row for row in wanted if row not in ORDER]
    if unknown:
        parser.error(f"--rows: no row {unknown[0]!r}; the rows: " + "; ".join(ORDER))
    jobs = []
    for label in wanted:
        seeds = (range(args.seeds) if label in CURVE_ROWS else range(args.dagger_seeds)
                 if label in (DAGGER_ROW, CONTROL_ROW) else range(1))
        jobs += [(label, seed) for seed in seeds]
    # The two rows of the efficiency curve first (seed by seed), so a bench cut short has them.
    jobs.sort(key=lambda job: (job[0] not in CURVE_ROWS, job[1] if job[0] in CURVE_ROWS else 0, ORDER.index(job[0])))
    if not args.table_only:
        for label, seed in jobs:
            result = run_row(args.work, prepared, label, seed, args, recipe)
            final = next(iter(result["closed_loop"].values()))
            print(f"[{label}, seed {seed}] SR {final['success']:.3f} SPL {final['spl']:.3f} "
                  f"({final['episodes']} episodes), trained in {result['train_seconds']:.0f} s", flush=True)
    results = [json.loads(p.read_text()) for p in sorted((args.work / "results").glob("*.json"))]
    reference = args.work / "reference"
    # Any all-four run still on disk (the reference agents need only its world settings).
    baselines_run = next((Path(r["run"]) for r in results if r["label"] == "all four"
                          and (Path(r["run"]) / "config.yaml").exists()), None)
    baselines = {}
    if baselines_run is not None:
        figures = _closed_loop(baselines_run, prepared, reference, args.episodes, args.max_steps,
                               step=recipe.schedule.total_steps, baselines=True)
        baselines = {label: value for label, value in figures.items() if not label.startswith("FutureNav")}
    args.out.mkdir(parents=True, exist_ok=True)
    text = table(results, baselines)
    (args.out / "table.md").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps({"results": results, "baselines": baselines}, indent=1))
    plot_curve(results, args.out / "curve.png")
    # The runs' page: their recipes, curves and closed-loop tables side by side, and the first
    # REPORT_CARDS episodes of each as cards saying which rows solved them. In --work: its images
    # are many, and --out is kept in the repository.
    runs = [result["run"] for result in results if (Path(result["run"]) / "config.yaml").exists()]
    if runs:
        _cli("report", *runs, "--world", str(prepared.world), "--evaluation", f"bench-{args.episodes}",
             "--episodes", str(REPORT_CARDS), "--out", str(args.work / "report"))
    print(text)
    print(f"wrote {args.out / 'table.md'}, results.json, curve.png"
          + (f"; the runs' report: {args.work / 'report' / 'index.html'}" if runs else ""))


if __name__ == "__main__":
    main()
