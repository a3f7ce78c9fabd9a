#!/usr/bin/env bash
# The main job on built-in sample data: write synthetic VLN-CE, StreamVLN and chat sources in
# their real layouts, build shards, cache spatial-feature targets (with the built-in demo
# encoder), inspect and verify the result, and export the released JSON.
# Usage: scripts/demo-formats.sh [OUT_DIR]   (default: ./fnav-demo-formats, replaced on each run)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
out=$(realpath -m "${1:-fnav-demo-formats}")

bash "$root/scripts/setup.sh"
export PATH="$venv/bin:$PATH"
rm -rf "$out/sources"
mapfile -t sources < <(python -c "from fnav_data.synthetic import write_sample; print('\n'.join(write_sample('$out/sources')))")
args=()
for s in "${sources[@]}"; do args+=(--source "$s"); done
set -x
fnav-data build-shards "${args[@]}" --out "$out/dataset" --overwrite
fnav-data encode-features "$out/dataset" --encoder random-projection --overwrite
fnav-data inspect "$out/dataset"
fnav-data inspect "$out/dataset" --sample 12
fnav-data verify "$out/dataset"
fnav-data export "$out/dataset" "$out/futurenav.json"
