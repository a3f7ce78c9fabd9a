#!/usr/bin/env bash
# The whole test suite: set-up, then the cheap gates (cargo fmt, ruff, stubtest of the _core stubs),
# then the Rust tests, clippy and pytest. Non-zero on the first failure.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${FNAV_VENV:-$HOME/.cache/fnav/venv}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/fnav/target}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1

cd "$root"
# pyo3's build script (clippy checks fnav-py) uses this interpreter rather than whichever python is
# on PATH, so a different PATH does not rebuild pyo3.
export PYO3_PYTHON="$venv/bin/python"

now_us() { echo "${EPOCHREALTIME/[.,]/}"; }  # microseconds (bash 5), whatever the locale's decimal mark
since() { local us=$(($(now_us) - $1)); echo "$((us / 1000000)).$((us / 100000 % 10)) s"; }

suite_start=$(now_us)
timings=()
# The time of every step so far, and the total (printed at the end, or where a step failed).
summary() {
  echo "== times: ${timings[*]}; total $(since "$suite_start")" >&2
}
trap 'summary' EXIT

# gate NAME COMMAND...: runs one check and prints how long it took; set -e stops the script if it fails.
gate() {
  local name=$1 start
  shift
  echo "== $name" >&2
  start=$(now_us)
  "$@"
  timings+=("$name $(since "$start") |")
  echo "== $name: passed in $(since "$start")" >&2
}

gate "set-up" bash "$root/scripts/setup.sh"
# Headless Chromium and chromedriver for the page tests (tests/test_view.py, tests/train/test_report.py).
gate "set-up (browser)" bash "$root/scripts/setup-browser.sh"
# The released FutureNav stack (transformers 4.57) for the parity tests against ../shared/reference;
# without that folder (a user's fresh clone) those tests skip and the stack is not needed.
if [[ -d "$root/../shared/reference/futurenav-release" ]]; then
  gate "set-up (released stack)" bash "$root/scripts/setup-released.sh"
fi

gate "cargo fmt --check" cargo fmt --check
gate "ruff check" "$venv/bin/ruff" check --quiet python tests src-train bench
gate "stubtest fnav_data._core" "$venv/bin/python" -m mypy.stubtest fnav_data._core \
  --allowlist python/fnav_data/stubtest-allowlist.txt
# --release --workspace: the dependencies, features and profile of set-up's extension build, so
# its compiled dependencies are reused (fnav-py itself has no Rust tests).
gate "cargo test (fnav-core)" cargo test --quiet --release --workspace
gate "cargo clippy" cargo clippy --all-targets --quiet -- -D warnings

echo "== pytest" >&2
start=$(now_us)
set +e
# Everything, the built-in world's learning test included (tests/train/test_learning_signal.py,
# ~5 of the suite's minutes). `bash scripts/test.sh -m "not learning"` leaves it out; `-m learning`
# runs only it.
# FNAV_STRICT_SKIPS=1: a test skipped for a missing test dependency fails (tests/strict_skips.py).
FNAV_STRICT_SKIPS=1 "$venv/bin/python" -m pytest -q "$@"
status=$?
set -e
timings+=("pytest $(since "$start")")
echo "== pytest: exit $status after $(since "$start")" >&2
if [[ $status -eq 5 ]]; then
  echo "pytest collected no tests" >&2
  exit 1
fi
exit $status
