#!/usr/bin/env bash
# The main job: a 7x7 PBS search (K = 20, 980 rollouts) of the bundled policy on the bundled
# scene. Exits 0 whenever the run completed, whatever it found; the pytest command itself exits 1
# on a blind spot, as a CI gate should.
set -uo pipefail
cd "$(dirname "$0")/.."
if [ ! -f examples/conftest.py ] || [ ! -d examples/checkpoints ]; then
  echo "make demo: the bundled example policy does not exist yet (examples/checkpoints/)."
  echo "It is trained by examples/train_policy.py; nothing is faked in its place."
  exit 1
fi
# --pbs-batch=16: 16 scenes in lockstep per worker, one batched policy call per step (the same
# outcomes as one at a time, in about 60% of the time)
.venv/bin/python -m pytest --pbs-grid=7 examples/ -n 2 --pbs-batch=16 --pbs-report=pbs-report -p no:cacheprovider
code=$?
case $code in
  0) echo "make demo: run complete, verdict PASS (no positional blind spot above the thresholds)";;
  1) echo "make demo: run complete, verdict FAIL (positional blind spot found; see above and pbs-report/)";;
  *) echo "make demo: the run did not complete (pytest exit code $code)"; exit $code;;
esac
exit 0
