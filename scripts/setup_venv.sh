#!/usr/bin/env bash
# Creates .venv/ at the repo root with everything pytest-pbs uses, pinned by requirements/lock.txt.
# The order matters: lerobot 0.4.4 pins torch<2.11, which excludes the torch 2.14.1 this project
# is tested with, so torch/torchvision go in first and lerobot goes in without its dependency
# metadata; the rest is resolved under the lock file (README "Use it in your project").
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
LOCK=requirements/lock.txt
stamp=.venv/.pbs-setup-done

if [ -f "$stamp" ] && [ "$stamp" -nt "$LOCK" ] && [ "$stamp" -nt pyproject.toml ] && [ "$stamp" -nt requirements/runtime.txt ]; then
  exit 0
fi
echo "[setup] creating .venv with $($PY --version)"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP=".venv/bin/python -m pip"
$PIP install -q -U "pip==25.3"
constraint=()
[ -f "$LOCK" ] && constraint=(-c "$LOCK")
echo "[setup] torch + torchvision"
$PIP install -q "torch==2.14.1" "torchvision==0.29.1"
echo "[setup] lerobot (no deps: its torch pin excludes the torch above)"
$PIP install -q --no-deps "lerobot==0.4.4"
echo "[setup] runtime + dev requirements"
$PIP install -q "${constraint[@]}" -r requirements/runtime.txt -r requirements/dev.txt
echo "[setup] pytest-pbs (editable)"
$PIP install -q --no-deps -e .
if [ ! -f "$LOCK" ]; then
  $PIP freeze --exclude-editable | grep -v '^-e' > "$LOCK"
  echo "[setup] wrote $LOCK"
fi
echo "[setup] headless Chromium for the HTML report tests (Debian packages)"
bash scripts/install_browser.sh || echo "[setup] no browser: the browser tests will skip"
touch "$stamp"
echo "[setup] done: .venv ready"
