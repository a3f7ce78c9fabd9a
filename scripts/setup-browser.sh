#!/usr/bin/env bash
# The page tests' browser (tests/browser.py): Debian's headless Chromium and its chromedriver,
# installed with apt when absent, quietly (one line; apt's output only if it fails). Where apt or
# root is not to be had it says what to install and leaves it: the page tests then skip, which
# fails the suite under FNAV_STRICT_SKIPS=1 (a missing test dependency).
set -euo pipefail
packages=(chromium chromium-driver)
if [[ -x /usr/bin/chromium && -x /usr/bin/chromedriver ]]; then
  exit 0
fi
as_root=()
if [[ $(id -u) -ne 0 ]]; then
  if sudo -n true 2>/dev/null; then
    as_root=(sudo -n)
  else
    echo "setup-browser: the page tests need ${packages[*]}: apt-get install ${packages[*]} (as root)" >&2
    exit 0
  fi
fi
if ! command -v apt-get >/dev/null; then
  echo "setup-browser: the page tests need Chromium and chromedriver at /usr/bin (no apt-get here)" >&2
  exit 0
fi
echo "setup-browser: installing ${packages[*]} with apt" >&2
log=$(mktemp)
trap 'rm -f "$log"' EXIT
install() { "${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${packages[@]}" >>"$log" 2>&1; }
# A fresh image may have no package lists yet: update once, then try again.
if ! install && ! { "${as_root[@]}" apt-get update -qq >>"$log" 2>&1 && install; }; then
  cat "$log" >&2
  echo "setup-browser: apt-get could not install ${packages[*]}" >&2
  exit 1
fi
