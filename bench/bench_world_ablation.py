"""The paper's component ablation, in miniature, in the built-in world (CPU; not CI).

    python bench/bench_world_ablation.py --work /tmp/ablation [--seeds 3] [--episodes 100]
        [--lr-scales 0.5,1,2] [--tune-episodes 100] [--lengths 1,2] [--rows all]
        [--dagger-seeds 3] [--dagger-rounds 3] [--dagger-beta 0.5] [--dagger-episodes N]
        [--set KEY=VALUE ...]
        [--out bench/results/world_ablation] [--table-only]

The world, shards and frozen random tiny-VGGT feature cache are the demo's
(``tests/train/learning_world.py``'s ``prepare_learning_world``: ``fnav-data synth-world``'s defaults), made
once under --work. The recipe is the demo's, ``src-train/configs/world-cpu.yaml``, with STOP's class
weight held at 8 (:data:`ABLATION_SETTINGS`), with the
objectives switched per row and ``model.init_seed`` = ``data.seed`` = the seed. Every row is run at
each of --lengths (multiples of the recipe's ``schedule.total_steps``), so that "learns faster" and
"learns better" are told apart:

* the learning rate of each row and length is its own: seed 0 is trained at each of --lr-scales
  (multiples of the recipe's ``optim.lr`` and of every ``optim.groups`` lr) and evaluated closed loop
  on the first --tune-episodes episodes of the world's tuning split (``val_tune``: held-out houses of
  its own); the best (SR, then SPL; the first listed on a tie) trains the row's seeds. ``val_unseen``
  is only reported, never chosen on. One value of --lr-scales tunes nothing;
* ``policy only``, ``all four``: --seeds seeds each, with the training-efficiency curve (the
  closed loop at every checkpoint, ``checkpoint.every`` of the recipe);
* ``+ inverse``, ``+ forward``, ``+ generation``: one seed each (seed 0);
* ``all four + DAgger``: --dagger-rounds DAgger rounds (``fnav-train dagger``: round R takes the
  expert's action with probability ``beta**R``, and trains on the expert data and every round's
  rollouts so far) from the all-four run of each of the first --dagger-seeds seeds, the rounds
  sharing the row's steps (each round ``steps // rounds``); and its control ``all four, same
  steps``: as many continuations of as many steps each from the same checkpoint on the expert data
  alone, so the two differ only in the DAgger data. Both take the all-four run's learning rate.

Each run is evaluated on the first --episodes ``val_unseen`` episodes (held-out houses): closed
loop (SR, SPL, nDTW, OS, NE) with instructions as given and shuffled across episodes, and open
loop on every held-out sample (policy accuracy and recall per action, inverse-dynamics accuracy,
forward/gen MSE relative to copying the current frame). A row's figures are the mean over its
seeds with the 95% bootstrap interval over all its episodes (every seed's episodes pooled).
The reference agents are evaluated once on the same episodes.

Every run's result is kept in --kept (default ``OUT/kept``, in the repository: ``results/*.json``, the
tuning trials in ``tuning/*.json``, the reference agents' figures), so the bench resumes, from a
fresh clone too, and can be filled in over several sittings; the runs themselves are in --work (a
DAgger row whose all-four run is gone trains it again: deterministic). ``--table-only`` writes the
table and curve from what is kept.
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


def _slug(label: str, seed: int, length: int = 1, lr_scale: float = 1.0) -> str:
    """A run's name; the recipe's own length and learning rate keep the older names (a --work
    filled before lengths and tuning existed resumes)."""
    name = label.replace(" ", "_").replace("+", "plus").replace(",", "")
    if length != 1:
        name += f"-x{length}"
    if lr_scale != 1.0:
        name += f"-lr{lr_scale:g}"
    return f"{name}-seed{seed}"


def _row_name(label: str, length: int) -> str:
    return label if length == 1 else f"{label}, {length}x steps"


def _cli(*args: str) -> None:
    from fnav_train import cli

    code = cli.main(list(args))
    if code != 0:
        raise SystemExit(f"fnav-train {' '.join(args[:2])} failed ({code})")


def _closed_loop(run: Path, prepared, out: Path, episodes: int, max_steps: int, *, step: int,
                 shuffled: bool = False, baselines: bool = False, split: str = "val_unseen") -> dict:
    """The run's summary (and the reference agents', when asked) and its per-episode figures."""
    summary_file = out / "summary.json"
    if not summary_file.exists():
        _cli("eval", str(run), "--step", str(step), "--world", str(prepared.world), "--split",
             split, "--episodes", str(episodes), "--max-steps", str(max_steps), "--maps", "0", "--out",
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


def _lr_settings(recipe, scale: float) -> list[str]:
    """The recipe's learning rates times ``scale``: ``optim.lr`` and every group's own."""
    if scale == 1.0:
        return []
    settings = [f"optim.lr={recipe.optim.lr * scale:.6g}"]
    for group, config in vars(recipe.optim.groups).items():
        if config.lr is not None:
            settings.append(f"optim.groups.{group}.lr={config.lr * scale:.6g}")
    return settings


def _settings(prepared, recipe, seed: int, length: int, lr_scale: float, overrides: list[str]) -> list[str]:
    """What every objective row's run sets over the recipe (its objectives apart): the bench's
    settings, then --set's, then the row's seed, length and learning rate."""
    steps = recipe.schedule.total_steps * length
    return [*ABLATION_SETTINGS, *overrides, f"data.datasets=[{prepared.train}]",
            f"model.spatial_weights={prepared.weights}",
            f"model.init_seed={seed}", f"data.seed={seed}", "logging.tensorboard=false", "logging.progress_bar=false",
            f"schedule.total_steps={steps}", f"checkpoint.keep_last={steps // recipe.checkpoint.every + 1}",
            *_lr_settings(recipe, lr_scale)]


def tuned_lr_scale(work: Path, prepared, label: str, length: int, args, recipe) -> float:
    """The learning-rate scale of an objective row at ``length``: the best of --lr-scales for seed
    0 on the tuning split (SR, then SPL; the first listed on a tie). Each trial is kept in
    --kept/tuning/."""
    from fnav_data.world.generate import TUNING_SPLIT

    if len(args.lr_scales) == 1:
        return args.lr_scales[0]
    steps = recipe.schedule.total_steps * length
    trials = {}
    for scale in args.lr_scales:
        kept = args.kept / "tuning" / f"{_slug(label, 0, length, scale)}-{TUNING_SPLIT}{args.tune_episodes}.json"
        if not kept.exists():
            run = work / "runs" / _slug(label, 0, length, scale)
            seconds = _train(run, _settings(prepared, recipe, 0, length, scale, args.set) + _objectives(label))
            figures = next(iter(_closed_loop(run, prepared, run / "eval" / "closed_loop" /
                                             f"{TUNING_SPLIT}-{args.tune_episodes}", args.tune_episodes,
                                             args.max_steps, step=steps, split=TUNING_SPLIT).values()))
            trial = {"label": label, "length": length, "lr_scale": scale, "settings": args.set,
                     "split": TUNING_SPLIT, "run": str(run.relative_to(work)),
                     "train_seconds": seconds, **{k: figures[k] for k in ("episodes", "success", "spl")}}
            kept.parent.mkdir(parents=True, exist_ok=True)
            kept.write_text(json.dumps(trial, indent=1))
            print(f"[tuning {_row_name(label, length)}, lr x{scale:g}] SR {trial['success']:.3f} "
                  f"SPL {trial['spl']:.3f} ({trial['episodes']} {TUNING_SPLIT} episodes)", flush=True)
        trials[scale] = _kept(kept, args)
    return max(args.lr_scales, key=lambda scale: (trials[scale]["success"], trials[scale]["spl"],
                                                   -args.lr_scales.index(scale)))


def _dagger_rounds(work: Path, prepared, parent: Path, label: str, seed: int, length: int, args, recipe) -> Path:
    """The DAgger rounds from ``parent``'s last checkpoint, or their control (as many continuations
    of as many steps on the expert data alone); the newest run."""
    steps = recipe.schedule.total_steps * length
    per_round = steps // args.dagger_rounds
    if label == DAGGER_ROW:
        _cli("dagger", str(parent), "--world", str(prepared.world), "--rounds", str(args.dagger_rounds),
             "--steps", str(per_round), "--beta", f"{args.dagger_beta:g}", "--seed", str(seed),
             *(["--episodes", str(args.dagger_episodes)] if args.dagger_episodes else []))
        return parent / "dagger" / f"round-{args.dagger_rounds}" / "run"
    previous = parent / "checkpoints" / f"step-{steps:07d}"
    run = parent
    for index in range(1, args.dagger_rounds + 1):
        run = work / "runs" / f"{_slug(label, seed, length)}-round{index}"
        _train(run, [f"model.init_checkpoint={previous}", f"data.tokenizer={parent / 'tokenizer.json'}",
                     f"schedule.total_steps={per_round}",
                     f"checkpoint.keep_last={per_round // recipe.checkpoint.every + 1}"],
               config=parent / "config.yaml")
        previous = run / "checkpoints" / f"step-{per_round:07d}"
    return run


def _baselines(args, prepared, recipe, results: list[dict]) -> dict:
    """The reference agents on the reported episodes: kept, or evaluated once with any all-four run
    of the recipe's length still in --work (they need only its world settings)."""
    kept = args.kept / f"reference-{args.episodes}.json"
    if kept.exists():
        return json.loads(kept.read_text())
    run = next((args.work / r["run"] for r in results if r["label"] == "all four" and _length(r) == 1
                and (args.work / r["run"] / "config.yaml").exists()), None)
    if run is None:
        return {}
    figures = _closed_loop(run, prepared, args.work / "reference", args.episodes, args.max_steps,
                           step=recipe.schedule.total_steps, baselines=True)
    baselines = {label: value for label, value in figures.items() if not label.startswith("FutureNav")}
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_text(json.dumps(baselines, indent=1))
    return baselines


def _kept(path: Path, args) -> dict:
    """A kept result or trial, refused when it was made with other --set settings than this bench's
    (its figures would be another recipe's)."""
    kept = json.loads(path.read_text())
    if kept.get("settings", []) != args.set:
        raise SystemExit(f"{path} was made with --set {kept.get('settings', [])}, this bench has --set {args.set}: "
                         "give it another --kept (default OUT/kept) and --work")
    return kept


def run_row(work: Path, prepared, label: str, seed: int, length: int, args, recipe) -> dict:
    """Trains (or reuses) one run at its row's tuned learning rate and evaluates it; the result is
    kept in --kept/results/."""
    parent_label = label if label in ROWS else "all four"
    lr_scale = tuned_lr_scale(work, prepared, parent_label, length, args, recipe)
    dagger = ({"dagger_rounds": args.dagger_rounds, "dagger_beta": args.dagger_beta,
               "dagger_episodes": args.dagger_episodes} if label not in ROWS else {})
    suffix = "" if not dagger or args.dagger_rounds == 1 else f"-rounds{args.dagger_rounds}"
    kept = args.kept / "results" / f"{_slug(label, seed, length, lr_scale)}{suffix}.json"
    if kept.exists():
        return _kept(kept, args)
    steps = recipe.schedule.total_steps * length
    if label in ROWS:
        run = work / "runs" / _slug(label, seed, length, lr_scale)
        seconds = _train(run, _settings(prepared, recipe, seed, length, lr_scale, args.set) + _objectives(label))
        final_step = steps
    else:  # the DAgger rounds and their control, from the all-four run of this seed
        run_row(work, prepared, "all four", seed, length, args, recipe)
        parent = work / "runs" / _slug("all four", seed, length, lr_scale)
        # A kept result whose run directory is gone (a fresh or cleared --work) retrains it: deterministic.
        _train(parent, _settings(prepared, recipe, seed, length, lr_scale, args.set) + _objectives("all four"))
        started = time.perf_counter()
        run = _dagger_rounds(work, prepared, parent, label, seed, length, args, recipe)
        seconds = time.perf_counter() - started
        final_step = steps // args.dagger_rounds
    result = {"label": label, "seed": seed, "length": length, "lr_scale": lr_scale, **dagger,
              "settings": args.set, "run": str(run.relative_to(work)),
              "train_seconds": seconds, "steps": steps, "open_loop": _open_loop(run, prepared, final_step)}
    evaluations = run / "eval" / "closed_loop"
    result["closed_loop"] = _closed_loop(run, prepared, evaluations / f"bench-{args.episodes}", args.episodes,
                                         args.max_steps, step=final_step)
    result["shuffled"] = _closed_loop(run, prepared, evaluations / f"bench-{args.episodes}-shuffled",
                                      args.episodes, args.max_steps, step=final_step, shuffled=True)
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


def _length(result: dict) -> int:
    return result.get("length", 1)


def table(results: list[dict], baselines: dict, tuning: list[dict]) -> str:
    header = ["row", "seeds", "lr (x recipe)", "SR (%)", "SR 95% CI", "SPL (%)", "SPL 95% CI", "nDTW (%)",
              "nDTW 95% CI", "SR shuffled (%)", "policy acc", "recall S/F/L/R", "inverse acc", "fwd MSE/copy",
              "gen MSE/copy"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    groups: dict[tuple[int, str], list[dict]] = {}
    for result in results:
        groups.setdefault((_length(result), result["label"]), []).append(result)

    def mean(values, scale=1.0, digits=1):
        values = [v for v in values if v is not None]
        return "-" if not values else f"{statistics.fmean(values) * scale:.{digits}f}"

    for length, label in sorted(groups, key=lambda key: (key[0], ORDER.index(key[1]))):
        rows = groups[(length, label)]
        final = [next(iter(r["closed_loop"].values())) for r in rows]
        shuffled = [next(iter(r["shuffled"].values())) for r in rows]
        pooled = {k: [v for f in final for v in f["per_episode"][k]] for k in ("success", "spl", "ndtw")}
        recall = "/".join(mean([r["open_loop"]["recall"][name] for r in rows], digits=2)
                          for name in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"))
        scales = sorted({r.get("lr_scale", 1.0) for r in rows})
        rounds = rows[0].get("dagger_rounds", 1) if label == DAGGER_ROW else 0
        lines.append("| " + " | ".join([
            _row_name(label, length) + (f" ({rounds} rounds)" if rounds > 1 else ""), str(len(rows)),
            ", ".join(f"{scale:g}" for scale in scales),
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
            f"{label} (reference agent)", "-", "-", f"{100 * figures['success']:.1f}", _interval(per["success"]),
            f"{100 * figures['spl']:.1f}", _interval(per["spl"]), f"{100 * figures['ndtw']:.1f}",
            _interval(per["ndtw"]), *["-"] * 6]) + " |")
    lines += _dagger_difference(groups)
    lines += _tuning_lines(tuning)
    return "\n".join(lines)


def _tuning_lines(tuning: list[dict]) -> list[str]:
    """Each row's learning-rate trials (seed 0, the tuning split) in one line."""
    trials: dict[tuple[int, str], list[dict]] = {}
    for trial in tuning:
        trials.setdefault((trial["length"], trial["label"]), []).append(trial)
    if not trials:
        return []
    lines = ["", "Learning rates tried (seed 0; SR / SPL % on the tuning split, the chosen one in bold):", ""]
    for length, label in sorted(trials, key=lambda key: (key[0], ORDER.index(key[1]))):
        rows = sorted(trials[(length, label)], key=lambda t: t["lr_scale"])
        best = max(rows, key=lambda t: (t["success"], t["spl"]))
        cells = [("**{}**" if t is best else "{}").format(
            f"x{t['lr_scale']:g}: {100 * t['success']:.1f} / {100 * t['spl']:.1f}") for t in rows]
        lines.append(f"- {_row_name(label, length)} ({rows[0]['episodes']} {rows[0]['split']} episodes): "
                     + ", ".join(cells))
    return lines


def _dagger_difference(groups: dict[tuple[int, str], list[dict]]) -> list[str]:
    """The DAgger rounds' effect: their SR minus the control's, paired over the same episodes of
    the same seeds (the 95% bootstrap interval of the per-episode differences), per length."""
    from fnav_train.evaluate.metrics import bootstrap_interval

    lines = []
    for length in sorted({length for length, _ in groups}):
        controls = {r["seed"]: r for r in groups.get((length, CONTROL_ROW), [])}
        differences, seeds = [], []
        for dagger in groups.get((length, DAGGER_ROW), []):
            control = controls.get(dagger["seed"])
            if control is None:
                continue
            ours, theirs = (next(iter(r["closed_loop"].values()))["per_episode"]["success"] for r in (dagger, control))
            differences += [a - b for a, b in zip(ours, theirs, strict=True)]
            seeds.append(dagger["seed"])
        if not differences:
            continue
        low, high = bootstrap_interval(differences)
        mean = statistics.fmean(differences)
        lines += ["", f"{_row_name(DAGGER_ROW, length)} minus {_row_name(CONTROL_ROW, length)}, paired over the "
                      f"same {len(differences)} episodes (seeds {', '.join(map(str, seeds))}): SR {100 * mean:+.1f} "
                      f"points, 95% CI {100 * low:+.1f} to {100 * high:+.1f}"]
    return lines


def plot_curve(results: list[dict], out: Path) -> None:
    """SR and SPL on the held-out episodes against training steps, policy only vs all four at each
    length (mean over seeds, the bars their spread)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    episodes = 0
    for length in sorted({_length(r) for r in results}):
        for label in CURVE_ROWS:
            rows = [r for r in results if r["label"] == label and _length(r) == length and "curve" in r]
            if not rows:
                continue
            episodes = next(iter(rows[0]["closed_loop"].values()))["episodes"]
            curves = [{int(step): figures for step, figures in r["curve"].items()} for r in rows]
            steps = sorted({step for curve in curves for step in curve})
            for axis, (key, name) in zip(axes, (("success", "SR (%)"), ("spl", "SPL (%)"))):
                values = [[100 * curve[step][key] for curve in curves if step in curve] for step in steps]
                means = [statistics.fmean(v) for v in values]
                spread = [statistics.stdev(v) if len(v) > 1 else 0.0 for v in values]
                axis.errorbar(steps, means, yerr=spread, marker="o", capsize=3,
                              label=f"{_row_name(label, length)} ({len(rows)} seeds)")
                axis.set_xlabel("training steps")
                axis.set_ylabel(name)
                axis.grid(alpha=0.3)
                axis.legend(fontsize=8)
    figure.suptitle(f"closed loop on {episodes} held-out-house episodes (mean ± sd over seeds)")
    figure.tight_layout()
    figure.savefig(out, dpi=120)


def _scales(text: str) -> list[float]:
    scales = [float(part) for part in text.split(",") if part.strip()]
    if not scales or any(scale <= 0 for scale in scales) or len(set(scales)) != len(scales):
        raise argparse.ArgumentTypeError(f"{text!r}: distinct positive numbers, comma-separated (e.g. 0.5,1,2)")
    return scales


def _lengths(text: str) -> list[int]:
    try:
        lengths = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        lengths = []
    if not lengths or any(length < 1 for length in lengths):
        raise argparse.ArgumentTypeError(f"{text!r}: positive whole multiples of the recipe's steps (e.g. 1,2)")
    return sorted(set(lengths))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "world_ablation")
    parser.add_argument("--seeds", type=int, default=3, help="seeds of policy only and all four (default 3)")
    parser.add_argument("--episodes", type=int, default=100, help="val_unseen episodes each run reports (default 100)")
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--lr-scales", type=_scales, default=[0.5, 1.0, 2.0],
                        help="learning rates each row tries, as multiples of the recipe's (default 0.5,1,2; "
                        "one value: no tuning)")
    parser.add_argument("--tune-episodes", type=int, default=100,
                        help="tuning-split (val_tune) episodes a learning rate is chosen on (default 100)")
    parser.add_argument("--lengths", type=_lengths, default=[1, 2],
                        help="schedule lengths, multiples of the recipe's steps (default 1,2)")
    parser.add_argument("--dagger-seeds", type=int, default=3, help="seeds of the DAgger pair (default 3)")
    parser.add_argument("--dagger-rounds", type=int, default=3, help="DAgger rounds, sharing the row's steps "
                        "(default 3)")
    parser.add_argument("--dagger-beta", type=float, default=0.5,
                        help="round R takes the expert's action with probability beta**R (default 0.5)")
    parser.add_argument("--dagger-episodes", type=int, default=None,
                        help="train episodes each DAgger round rolls out (default: all)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a recipe setting for every run, over the bench's own (repeatable; e.g. "
                        "schedule.total_steps=40 to try the bench out; kept results must have the same)")
    parser.add_argument("--rows", default="all", help="';'-separated rows to run (a label may hold a comma; "
                        "default all): " + "; ".join(ORDER))
    parser.add_argument("--kept", type=Path, default=None,
                        help="where each run's result and each tuning trial is kept, so that the bench resumes "
                        "(default OUT/kept: in the repository, so a fresh clone resumes; the runs themselves "
                        "stay in --work)")
    parser.add_argument("--table-only", action="store_true", help="write the table and curve of what --work holds")
    args = parser.parse_args()
    if args.dagger_rounds < 1:
        parser.error("--dagger-rounds: at least 1")
    args.kept = args.kept or args.out / "kept"
    from learning_world import prepare_learning_world
    from fnav_data.world import load_world
    from fnav_data.world.generate import TUNING_SPLIT
    from fnav_train.run.loading import load_run_config

    args.work.mkdir(parents=True, exist_ok=True)
    prepared = prepare_learning_world(args.work)
    splits = load_world(prepared.world)["summary"]["splits"]
    if len(args.lr_scales) > 1 and not splits.get(TUNING_SPLIT, {}).get("episodes"):
        parser.error(f"{prepared.world} has no {TUNING_SPLIT} episodes to tune on (a world written before the "
                     "tuning split existed): use a new --work, or --lr-scales 1 to tune nothing")
    recipe = load_run_config(WORLD_CPU, [*args.set, f"data.datasets=[{prepared.train}]"])
    wanted = ORDER if args.rows == "all" else [row.strip() for row in args.rows.split(";")]
    unknown = [row for row in wanted if row not in ORDER]
    if unknown:
        parser.error(f"--rows: no row {unknown[0]!r}; the rows: " + "; ".join(ORDER))
    jobs = []
    for length in args.lengths:
        for label in wanted:
            seeds = (range(args.seeds) if label in CURVE_ROWS else range(args.dagger_seeds)
                     if label in (DAGGER_ROW, CONTROL_ROW) else range(1))
            jobs += [(length, label, seed) for seed in seeds]
    # The recipe's length first, and in it the two rows of the efficiency curve (seed by seed), so a
    # bench cut short has them.
    jobs.sort(key=lambda job: (job[0], job[1] not in CURVE_ROWS, job[2] if job[1] in CURVE_ROWS else 0,
                               ORDER.index(job[1])))
    if not args.table_only:
        for length, label, seed in jobs:
            result = run_row(args.work, prepared, label, seed, length, args, recipe)
            final = next(iter(result["closed_loop"].values()))
            print(f"[{_row_name(label, length)}, seed {seed}, lr x{result['lr_scale']:g}] SR {final['success']:.3f} "
                  f"SPL {final['spl']:.3f} ({final['episodes']} episodes), trained in {result['train_seconds']:.0f} s",
                  flush=True)
    results = [_kept(p, args) for p in sorted((args.kept / "results").glob("*.json"))]
    tuning = [_kept(p, args) for p in sorted((args.kept / "tuning").glob("*.json"))]
    if not results:  # the table and curve already in --out are another sitting's: leave them
        print(f"no run's result is kept in {args.kept / 'results'} yet: nothing written to {args.out}")
        return
    baselines = _baselines(args, prepared, recipe, results)
    args.out.mkdir(parents=True, exist_ok=True)
    text = table(results, baselines, tuning)
    (args.out / "table.md").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps({"results": results, "tuning": tuning,
                                                       "baselines": baselines}, indent=1))
    plot_curve(results, args.out / "curve.png")
    # The runs' page: their recipes, curves and closed-loop tables side by side, and the first
    # REPORT_CARDS episodes of each as cards saying which rows solved them. In --work: its images
    # are many, and --out is kept in the repository.
    runs = [str(args.work / r["run"]) for r in results if (args.work / r["run"] / "config.yaml").exists()]
    if runs:
        _cli("report", *runs, "--world", str(prepared.world), "--evaluation", f"bench-{args.episodes}",
             "--episodes", str(REPORT_CARDS), "--out", str(args.work / "report"))
    print(text)
    print(f"wrote {args.out / 'table.md'}, results.json, curve.png"
          + (f"; the runs' report: {args.work / 'report' / 'index.html'}" if runs else ""))


if __name__ == "__main__":
    main()
