#!/usr/bin/env bash
# make demo-libero: the 7x7 PBS map of the bundled LIBERO policy (LeRobot ACT trained here on
# scripted-expert demos of libero_spatial task 0; examples/libero/README.md) with LIBERO's own
# success check, -n 2, report and manifest in pbs-report/libero/. K rollouts per cell:
# PBS_LIBERO_K (default 4: on 2 CPU cores the run takes tens of minutes). Prints the wall and
# CPU time. Exits 0 whenever the run completed, whatever it found.
set -uo pipefail
cd "$(dirname "$0")/.."
K=${PBS_LIBERO_K:-4}
if [ ! -f examples/libero/checkpoints/act_libero_spatial0/config.json ]; then
  echo "make demo-libero: the bundled LIBERO policy does not exist yet"
  echo "(examples/libero/checkpoints/act_libero_spatial0; train it with examples/libero/train_libero_policy.py all)."
  exit 1
fi
start=$(date +%s)
/usr/bin/time -f "make demo-libero: %e s wall, %U s user + %S s sys CPU (this process and its workers)" \
  env PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" .venv-libero/bin/python -m pytest examples/libero -n 2 --pbs-grid=7 --pbs-k="$K" \
  --pbs-report=pbs-report/libero -p no:cacheprovider "$@"
code=$?
echo "make demo-libero: 7x7, K = $K, $(( $(date +%s) - start )) s wall; load: $(uptime | sed 's/.*load/load/')"
case $code in
  0) echo "make demo-libero: run complete, verdict PASS (no positional blind spot above the thresholds)";;
  1) echo "make demo-libero: run complete, verdict FAIL (positional blind spot found; see pbs-report/libero/)";;
  *) echo "make demo-libero: the run did not complete (pytest exit code $code)"; exit $code;;
esac
exit 0
