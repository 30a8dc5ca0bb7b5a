#!/usr/bin/env bash
# Install Debian's headless Chromium (chromium + chromium-driver) for the browser tests of the
# HTML report (tests/report/test_html_browser.py, marker "browser").
# Idempotent and quiet; prints one line saying what it did. Never fails the set-up: where apt is
# unavailable (no root, no network, not Debian) it says so and the browser tests skip.
set -u
have() { command -v "$1" >/dev/null 2>&1; }
if have chromium && have chromedriver; then
  echo "install_browser: chromium and chromedriver already installed ($(command -v chromium))"
  exit 0
fi
if ! have apt-get; then
  echo "install_browser: apt-get not found; skipping (browser tests will skip)"
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if have sudo && sudo -n true >/dev/null 2>&1; then
    SUDO="sudo -n"
  else
    echo "install_browser: not root and no passwordless sudo; skipping (browser tests will skip)"
    exit 0
  fi
fi
export DEBIAN_FRONTEND=noninteractive
log="$(mktemp -t install_browser.XXXXXX)"
if ! $SUDO apt-get install -y -q --no-install-recommends chromium chromium-driver >"$log" 2>&1; then
  # the package lists may be stale or missing: refresh them once and retry
  if ! { $SUDO apt-get update -q && $SUDO apt-get install -y -q --no-install-recommends \
      chromium chromium-driver; } >>"$log" 2>&1; then
    echo "install_browser: apt-get could not install chromium (see $log); browser tests will skip"
    exit 0
  fi
fi
rm -f "$log"
echo "install_browser: installed $(chromium --version 2>/dev/null || echo chromium) and chromedriver"
exit 0
