#!/usr/bin/env bash
# make demo-libero: the 7x7 PBS map of the bundled LIBERO policy (LeRobot ACT trained here on
# scripted-expert demos of libero_spatial task 0; examples/libero/README.md) with LIBERO's own
# success check, -n 2, report and manifest in pbs-report/libero/. K rollouts per cell:
# PBS_LIBERO_K (default 4; the committed maps in docs/libero-demo/ are PBS_LIBERO_K=20). Rollouts
# are a pure function of (position, seed), so the same command gives the same map. Prints the
# map's figures (FR, scan p, Moran's I, region, feasible cells) and the wall and CPU time, per
# rollout too. Exits 0 whenever the run completed, whatever it found.
# PBS_LIBERO_POLICY: the checkpoint folder (default: act_libero_spatial0_far, the policy with a
# blind spot, whose K = 20 map is docs/libero-demo/blind-spot/; act_libero_spatial0 is the one
# without); PBS_LIBERO_OUT: the report folder (default pbs-report/libero).
set -uo pipefail
cd "$(dirname "$0")/.."
K=${PBS_LIBERO_K:-4}
PY=.venv-libero/bin/python
OUT=${PBS_LIBERO_OUT:-pbs-report/libero}
POLICY=${PBS_LIBERO_POLICY:-examples/libero/checkpoints/act_libero_spatial0_far}
if [ ! -f "$POLICY/config.json" ]; then
  echo "make demo-libero: PBS_LIBERO_POLICY=$POLICY is not a LeRobot checkpoint folder (no config.json)"
  echo "(the bundled ones are in examples/libero/checkpoints; train one with examples/libero/train_libero_policy.py all)."
  exit 1
fi
start=$(date +%s)
times=$(mktemp)
/usr/bin/time -o "$times" -f "%e %U %S" \
  env PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" "$PY" -m pytest examples/libero -n 2 --pbs-grid=7 \
  --pbs-k="$K" --pbs-report="$OUT" --pbs-policy="$POLICY" -p no:cacheprovider "$@"
code=$?
read -r wall user sys < <(tail -n 1 "$times")  # time -o adds a line when the exit is not 0
rm -f "$times"
echo "make demo-libero: $POLICY, 7x7, K = $K, $(( $(date +%s) - start )) s wall; load: $(uptime | sed 's/.*load/load/')"
"$PY" - "$OUT" "$wall" "$user" "$sys" <<'EOF'
import json, pathlib, sys

out, wall, user, system = sys.argv[1], *map(float, sys.argv[2:])
reports = sorted(pathlib.Path(out).glob("*.report.json"))
if reports:
    r = json.loads(reports[0].read_text())
    feasible = [c for c in r["cells"] if c.get("feasible", c["n"] > 0)]
    regions = "; ".join(
        f"{len(g['cells'])} cells {['r%dc%d' % tuple(c) for c in g['cells']]}, LLR {g['llr']:.1f}, "
        f"FR in {g['p_in']:.2f} / out {g['p_out']:.2f}"
        for g in r["regions"]
    ) or "none"
    moran = "n/a" if r["morans_i"] is None else f"{r['morans_i']:.3f} (p {r['morans_p']})"
    print(
        f"make demo-libero: {r['n_rollouts']} rollouts ({r['n_errors']} errors) in "
        f"{len(feasible)} of {r['grid'] ** 2} cells with a feasible point; FR {r['fr']:.3f}; "
        f"scan p {r['scan_p']}; Moran's I {moran}; regions: {regions}"
    )
    n = max(r["n_rollouts"] + r["n_errors"], 1)
    print(
        f"make demo-libero: {wall:.0f} s wall, {user:.0f} s user + {system:.0f} s sys CPU "
        f"(this process and its workers): {(user + system) / n:.2f} s CPU per rollout"
    )
EOF
case $code in
  0) echo "make demo-libero: run complete, verdict PASS (no positional blind spot above the thresholds)";;
  1) echo "make demo-libero: run complete, verdict FAIL (positional blind spot found; see $OUT/)";;
  *) echo "make demo-libero: the run did not complete (pytest exit code $code)"; exit $code;;
esac
exit 0
