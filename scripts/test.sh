#!/usr/bin/env bash
# The whole test suite: set-up, Rust unit and integration tests, then pytest. Non-zero on any failure.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/fnav/target}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1

bash "$root/scripts/setup.sh"
cd "$root"
echo "== cargo test (fnav-core)" >&2
cargo test --quiet -p fnav-core
echo "== pytest" >&2
set +e
"$venv/bin/python" -m pytest -q "$@"
status=$?
set -e
if [[ $status -eq 5 ]]; then
  echo "pytest collected no tests" >&2
  exit 1
fi
exit $status
