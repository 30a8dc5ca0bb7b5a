#!/usr/bin/env bash
# Checks that pytest-pbs works as an installed plugin, the way a user's project gets it:
#   1. build the wheel and the sdist from this checkout (no network: --no-isolation, the build
#      backend of the project's .venv);
#   2. install the wheel with the [sim,report] extras, NOT editable, into a fresh throwaway venv,
#      at the versions pinned by requirements/lock.txt (uv from its cache when .venv has it,
#      else pip);
#   3. from a temp folder outside the repo, run README's first test (the bundled tabletop scene,
#      its scripted expert as the policy) on a 3 x 3 grid under `-n 2`, and check that the
#      plugin came from the venv and that the report and its HTML were written; then the worked
#      example of docs/scenes-and-policies.md (a user's own scene), which must find its band.
# With --lerobot it also follows docs/installing.md for the LeRobot stack in a
# second venv, with pip ([sim,lerobot,report], then lerobot 0.4.4 without its deps), fetches
# examples/ (the main job and the bundled policy) from the sdist, and runs the main job on a
# 3 x 3 grid from yet another folder.
# Prints the wheel and sdist sizes and the time of each step. Exit status 0 only if all passed.
# Environment: PYTHON (default python3.11), PBS_CHECK_PIP=1 (pip even where uv is there), PBS_CHECK_DIR (work folder; default a new temp dir,
# removed at the end unless PBS_CHECK_KEEP=1).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
lerobot=0
[ "${1:-}" = "--lerobot" ] && lerobot=1
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
BUILD_PY=${BUILD_PYTHON:-$REPO/.venv/bin/python}
work=${PBS_CHECK_DIR:-$(mktemp -d /tmp/pbs-check-install.XXXXXX)}
mkdir -p "$work"
cleanup() { [ "${PBS_CHECK_KEEP:-0}" = 1 ] || rm -rf "$work"; }
trap cleanup EXIT
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export PIP_DISABLE_PIP_VERSION_CHECK=1
now() { date +%s.%N; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
fail() { echo "[check-install] FAIL: $*" >&2; exit 1; }

t0=$(now)
rm -rf "$work/dist" "$work/venv" "$work/venv-lerobot" "$work/project" "$work/fetch" "$work/elsewhere"
# setuptools leaves build/ and pytest_pbs.egg-info/ in the checkout; remove them unless they
# were there before (an egg-info beside the editable install would list the plugin twice).
leftovers=()
for d in build pytest_pbs.egg-info; do [ -e "$d" ] || leftovers+=("$REPO/$d"); done
"$BUILD_PY" -m build --no-isolation --outdir "$work/dist" . >"$work/build.log" 2>&1 \
  || { tail -20 "$work/build.log"; fail "building the wheel and sdist (log above)"; }
[ ${#leftovers[@]} -eq 0 ] || rm -rf "${leftovers[@]}"
wheel=$(ls "$work"/dist/pytest_pbs-*.whl)
sdist=$(ls "$work"/dist/pytest_pbs-*.tar.gz)
t1=$(now)
"$BUILD_PY" -c 'import sys, zipfile; sys.exit("pytest_pbs/scenes/tabletop.xml" not in zipfile.ZipFile(sys.argv[1]).namelist())' \
  "$wheel" || fail "the wheel lacks the scene MJCF"
echo "[check-install] built in $(secs "$t0" "$t1") s: $(basename "$wheel") $(du -k "$wheel" | cut -f1) KiB," \
  "$(basename "$sdist") $(du -k "$sdist" | cut -f1) KiB"

# uv (in .venv, a dev requirement) installs the [sim,report] stack in about 3 s from its cache
# (9 s cold from a local index) where pip takes 25-65 s on this 2-core machine; its cache lives
# in .venv/, not in the home folder. pip's configured indexes are passed on (uv does not read
# pip.conf). Without uv, plain venv + pip.
VPY=$work/venv/bin/python
UV=$REPO/.venv/bin/uv
if [ -x "$UV" ] && [ "${PBS_CHECK_PIP:-0}" != 1 ]; then
  installer=uv
  export UV_CACHE_DIR=${UV_CACHE_DIR:-$REPO/.venv/.uv-cache}
  index_args=(--index-strategy unsafe-best-match)  # what pip does: best version over all indexes
  for url in ${PIP_EXTRA_INDEX_URL:-$("$BUILD_PY" -m pip config get global.extra-index-url 2>/dev/null || true)}; do
    index_args+=(--extra-index-url "$url")
  done
  for dir in ${PIP_FIND_LINKS:-$("$BUILD_PY" -m pip config get global.find-links 2>/dev/null || true)}; do
    index_args+=(--find-links "$dir")
  done
  "$UV" venv -q -p "$PY" "$work/venv"
  "$UV" pip install -q -p "$VPY" "${index_args[@]}" -c requirements/lock.txt "$wheel[sim,report]" pytest-xdist \
    || fail "uv pip install '$(basename "$wheel")[sim,report]' pytest-xdist into a fresh venv"
else
  installer=pip
  "$PY" -m venv "$work/venv"
  "$VPY" -m pip install -q -c requirements/lock.txt "$wheel[sim,report]" pytest-xdist \
    2> >(grep -v "is ignored: it is neither" >&2) \
    || fail "pip install '$(basename "$wheel")[sim,report]' pytest-xdist into a fresh venv"
fi
t2=$(now)
echo "[check-install] fresh venv + $installer install '[sim,report]' pytest-xdist: $(secs "$t1" "$t2") s" \
  "($(du -sm "$work/venv" | cut -f1) MB)"

# The user's project: a folder nowhere near this checkout, with README's first test at the path
# it suggests and docs/scenes-and-policies.md's worked example, both extracted from the pages
# themselves (so the pages are what is checked).
project=$work/project
mkdir -p "$project/tests/pbs" "$project/guide"
"$BUILD_PY" - "$REPO" "$project" <<'EOF'
import re, sys
from pathlib import Path

repo, project = Path(sys.argv[1]), Path(sys.argv[2])
blocks = re.findall(r"```(\w+)\n(.*?)```", (repo / "README.md").read_text(), flags=re.S)
code = next(b for lang, b in blocks if lang == "python" and "mark.pbs" in b)
(project / "tests" / "pbs" / "test_expert_pbs.py").write_text(code)
guide = (repo / "docs" / "scenes-and-policies.md").read_text()
for m in re.finditer(r"<!-- file: ([\w.]+) -->\n```python\n(.*?)\n```", guide, flags=re.S):
    (project / "guide" / m.group(1)).write_text(m.group(2) + "\n")
EOF
cd "$project"
where=$("$VPY" -c "import pytest_pbs; print(pytest_pbs.__file__)")
case $where in
  "$work/venv/"*) ;;
  *) fail "pytest_pbs imported from $where, not from the throwaway venv" ;;
esac
"$VPY" -m pytest tests/pbs -n 2 --pbs-grid=3 --pbs-k=2 --pbs-report=pbs-report -p no:cacheprovider -q \
  >"$work/user.log" 2>&1 || { tail -30 "$work/user.log"; fail "README's first test, 3x3 (log above)"; }
"$VPY" - <<'EOF' || fail "the report of README's first test"
import json
report = json.load(open("pbs-report/test_expert_pbs__test_expert_has_no_blind_spot.report.json"))
assert report["grid"] == 3, report["grid"]
assert report["n_errors"] == 0, report["n_errors"]
assert report["n_rollouts"] > 0, report["n_rollouts"]
EOF
[ -f pbs-report/test_expert_pbs__test_expert_has_no_blind_spot.html ] \
  || fail "README's first test wrote no HTML report ([report] extra)"
t3=$(now)
echo "[check-install] README's first test from $project under -n 2: passed, report and HTML" \
  "written ($(secs "$t2" "$t3") s)"
cd "$project/guide"
code=0
"$VPY" -m pytest test_slider_pbs.py --pbs-grid=7 --pbs-k=10 -n 2 -p no:cacheprovider -q \
  >"$work/guide.log" 2>&1 || code=$?
{ [ "$code" = 1 ] && grep -q "significant blind spot" "$work/guide.log"; } \
  || { tail -30 "$work/guide.log"; fail "the scene guide's example (exit $code; it must find the band)"; }
t3b=$(now)
echo "[check-install] docs/scenes-and-policies.md's example: the blind band found, exit 1 as the" \
  "page says ($(secs "$t3" "$t3b") s)"
cd "$REPO"

if [ "$lerobot" = 1 ]; then
  # README "Use it in your project", LeRobot part, word for word with plain pip, in a venv of
  # its own.
  "$PY" -m venv "$work/venv-lerobot"
  VPY=$work/venv-lerobot/bin/python
  quiet() { "$@" 2> >(grep -v "is ignored: it is neither" >&2); }
  quiet "$VPY" -m pip install -q -U pip || fail "pip install -U pip"
  quiet "$VPY" -m pip install -q "$wheel[sim,lerobot,report]" pytest-xdist \
    || fail "pip install '[sim,lerobot,report]' pytest-xdist"
  quiet "$VPY" -m pip install -q --no-deps "lerobot==0.4.4" || fail "pip install --no-deps lerobot==0.4.4"
  t4=$(now)
  echo "[check-install] fresh venv + pip install '[sim,lerobot,report]' + lerobot 0.4.4 --no-deps:" \
    "$(secs "$t3" "$t4") s ($(du -sm "$work/venv-lerobot" | cut -f1) MB)"
  "$VPY" -c "import torch, torchvision, lerobot; from lerobot.policies.act.modeling_act import ACTPolicy; \
print('[check-install] torch', torch.__version__, 'torchvision', torchvision.__version__)"
  # The documented fetch of examples/, here from the sdist just built instead of the index.
  fetch=$work/fetch
  mkdir -p "$fetch"
  cd "$fetch"
  "$VPY" -m pip download -q --no-deps --no-binary pytest-pbs --no-index --find-links "$work/dist" \
    --no-build-isolation -d . "pytest-pbs==$(basename "$wheel" | cut -d- -f2)" \
    || fail "pip download of the sdist"
  tar xzf pytest_pbs-*.tar.gz --strip-components=1 --wildcards 'pytest_pbs-*/examples'
  [ -f examples/checkpoints/act_tabletop/model.safetensors ] || fail "the sdist lacks the bundled policy"
  elsewhere=$work/elsewhere
  mkdir -p "$elsewhere"
  cd "$elsewhere"
  code=0
  "$VPY" -m pytest "$fetch/examples/" -n 2 --pbs-grid=3 --pbs-k=2 \
    --pbs-report=report -p no:cacheprovider -q >"$work/main.log" 2>&1 || code=$?
  [ "$code" -le 1 ] || { tail -30 "$work/main.log"; fail "the main job (exit $code, log above)"; }
  ls report/*.report.json report/*.html >/dev/null || fail "the main job wrote no report"
  t5=$(now)
  echo "[check-install] main job (bundled ACT policy, 3x3, -n 2) from $elsewhere: exit $code" \
    "(0 pass, 1 blind spot), report written ($(secs "$t4" "$t5") s)"
  cd "$REPO"
fi
echo "[check-install] OK"
