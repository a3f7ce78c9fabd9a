#!/usr/bin/env bash
# One-time (then incremental) set-up: a virtual environment outside the checkout with the pinned
# requirements, the native extension built in release mode, and the trainer package. Safe to
# rerun; it only redoes what changed. Prints the environment to use.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
# One cargo target directory shared by every checkout (CI's fresh clones included).
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/fnav/target}

if [[ ! -x "$venv/bin/python" ]]; then
  echo "setup: creating virtual environment $venv" >&2
  python3 -m venv "$venv"
fi
stamp="$venv/.fnav-requirements.sha256"
want=$(sha256sum "$root/requirements.txt" | cut -d' ' -f1)
if [[ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]]; then
  echo "setup: installing pinned requirements (the first time downloads torch, several GB)" >&2
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$root/requirements.txt"
  echo "$want" >"$stamp"
fi

echo "setup: building the native extension (release)" >&2
(cd "$root" && VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" maturin develop --release --quiet)
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e "$root/src-train"
echo "setup: ready; activate with: source $venv/bin/activate" >&2
