#!/usr/bin/env bash
# The main job, end to end on data it makes itself, on CPU:
#   built-in world -> VLN-CE files -> shards -> spatial-feature cache -> FutureNav training (tiny
#   model from scratch, all four objectives, the closed-loop learning curve while it trains) ->
#   open-loop and closed-loop evaluation on held-out houses (VLN-CE metrics with 95% intervals,
#   against the random and forward-then-stop agents, and with the instructions shuffled) ->
#   tables, pictures and the report page.
# Usage: scripts/demo.sh [OUT_DIR]   (default: ./fnav-demo; its contents are replaced)
# Environment: FNAV_DEMO_STEPS (training steps, default: the recipe's), FNAV_DEMO_EPISODES
# (closed-loop episodes, default 100), FNAV_DEMO_MAX_STEPS (closed-loop step limit, default 120:
# the experts need at most ~80 here; VLN-CE's 500 only costs CPU time for an agent that does not
# stop).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
out=$(realpath -m "${1:-fnav-demo}")
episodes=${FNAV_DEMO_EPISODES:-100}
max_steps=${FNAV_DEMO_MAX_STEPS:-120}
steps=()
if [[ -n "${FNAV_DEMO_STEPS:-}" ]]; then
  steps=(--set "schedule.total_steps=$FNAV_DEMO_STEPS")
fi

bash "$root/scripts/setup.sh"
export PATH="$venv/bin:$PATH"
world=$out/world
spatial=$out/vggt-tiny.safetensors
started=$(date +%s)
set -x
# 1. The world (fnav-data synth-world's defaults): training houses and held-out ones; expert
#    episodes with frames, in the real VLN-CE layout.
fnav-data synth-world "$world" --overwrite
# 2. Shards of the train split and of the held-out-house split.
for split in train val_unseen; do
  fnav-data build-shards --source "vlnce:$world/vlnce/$split/$split.json.gz,frames=$world/frames/$split,name=world-$split" \
    --out "$out/datasets/$split" --overwrite
done
# 3. One frozen spatial encoder (random tiny VGGT) for the model's input and for the targets.
fnav-train spatial-weights "$spatial" --size tiny --overwrite
for split in train val_unseen; do
  fnav-data encode-features "$out/datasets/$split" --encoder vggt --option "weights=$spatial" --option size=tiny \
    --name targets --overwrite
done
# 4. Train a tiny FutureNav from scratch with the four objectives; the closed loop on 24 held-out
#    episodes every eval.every steps is the learning curve of the plot.
rm -rf "$out/run"
fnav-train train --config "$root/src-train/configs/world-cpu.yaml" --out "$out/run" \
  --set "data.datasets=[$out/datasets/train]" --set "model.spatial_weights=$spatial" \
  --set "eval.world=$world" "${steps[@]}"
fnav-train plot "$out/run"
# 5. Open loop on held-out houses, then closed loop against the two baselines, then the same agent
#    with every episode given another episode's instruction (what reading the instruction is worth).
fnav-train eval "$out/run" --dataset "$out/datasets/val_unseen" --batch-size 32
fnav-train eval "$out/run" --world "$world" --split val_unseen --episodes "$episodes" --max-steps "$max_steps"
fnav-train eval "$out/run" --world "$world" --split val_unseen --episodes "$episodes" --max-steps "$max_steps" \
  --shuffle-instructions --no-baselines --maps 0
# 6. The report: recipe, curves, tables and one card per held-out episode and agent (its map, the
#    frames the agent saw, the actions it took), one page to open from the file system.
fnav-train report "$out/run" --out "$out/run/report"
set +x
echo
echo "demo done in $(( $(date +%s) - started )) s. Pictures: $out/run/plots/losses.png, $out/run/eval/closed_loop/val_unseen/maps.png"
echo "Tables: $out/run/eval/open_loop.json, $out/run/eval/closed_loop/val_unseen/table.md," \
  "$out/run/eval/closed_loop/val_unseen-shuffled/table.md"
echo "Report: $out/run/report/index.html (open it in a browser: file://$out/run/report/index.html)"
