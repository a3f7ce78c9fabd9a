#!/usr/bin/env bash
# The main job, end to end on data it makes itself, on CPU in a few minutes:
#   built-in world -> VLN-CE files -> shards -> spatial-feature cache -> FutureNav training (tiny
#   model, all four objectives) -> open-loop and closed-loop evaluation (VLN-CE metrics, against
#   the random and forward-then-stop agents) -> tables and pictures.
# Usage: scripts/demo.sh [OUT_DIR]   (default: ./fnav-demo; its contents are replaced)
# Environment: FNAV_DEMO_STEPS (training steps, default 600), FNAV_DEMO_EPISODES (closed-loop
# episodes, default 12), FNAV_DEMO_MAX_STEPS (closed-loop step limit, default 120: the experts
# need at most ~100 here; VLN-CE's 500 only costs CPU time for an agent that does not stop).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
out=$(realpath -m "${1:-fnav-demo}")
steps=${FNAV_DEMO_STEPS:-600}
episodes=${FNAV_DEMO_EPISODES:-12}
max_steps=${FNAV_DEMO_MAX_STEPS:-120}

bash "$root/scripts/setup.sh"
export PATH="$venv/bin:$PATH"
world=$out/world
spatial=$out/vggt-tiny.safetensors
started=$(date +%s)
set -x
# 1. The world: 6 training houses, 2 held-out ones; expert episodes with frames.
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
# 4. Train a tiny FutureNav from scratch with the four objectives.
rm -rf "$out/run"
fnav-train train --config "$root/src-train/configs/world-cpu.yaml" --out "$out/run" \
  --set "data.datasets=[$out/datasets/train]" --set "model.spatial_weights=$spatial" \
  --set "schedule.total_steps=$steps"
fnav-train plot "$out/run"
# 5. Open loop on held-out houses, then closed loop against the two baselines.
fnav-train eval "$out/run" --dataset "$out/datasets/val_unseen" --max-batches 60
fnav-train eval "$out/run" --world "$world" --split val_unseen --episodes "$episodes" --max-steps "$max_steps"
set +x
echo
echo "demo done in $(( $(date +%s) - started )) s. Pictures: $out/run/plots/losses.png, $out/run/eval/closed_loop/val_unseen/maps.png"
echo "Tables: $out/run/eval/open_loop.json, $out/run/eval/closed_loop/val_unseen/table.md"
