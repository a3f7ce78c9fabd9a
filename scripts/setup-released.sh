#!/usr/bin/env bash
# The released FutureNav code's own stack, for the parity tests (tests/train/released/): the pinned
# scripts/released-requirements.txt installed with pip --target into a folder outside the checkout
# (~/.cache/fnav/released, or $FNAV_RELEASED_ENV). The tests run the released code in a subprocess
# with that folder first on PYTHONPATH, beside the project's torch. Safe to rerun: it reinstalls only
# when the requirements change. Needs scripts/setup.sh's virtual environment (for pip and torch).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
target=${FNAV_RELEASED_ENV:-$HOME/.cache/fnav/released}
requirements="$root/scripts/released-requirements.txt"

stamp="$target/.fnav-requirements.sha256"
want=$(sha256sum "$requirements" | cut -d' ' -f1)
if [[ "$(cat "$stamp" 2>/dev/null || true)" == "$want" ]]; then
  exit 0
fi
echo "setup-released: installing the released stack (transformers 4.57) into $target" >&2
rm -rf "$target.partial"
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps --target "$target.partial" -r "$requirements"
echo "$want" >"$target.partial/.fnav-requirements.sha256"
rm -rf "$target"
mv "$target.partial" "$target"
echo "setup-released: ready in $target" >&2
