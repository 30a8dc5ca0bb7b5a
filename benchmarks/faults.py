"""Fault injection: what each fault does to a pytest-pbs run, and what survives it.

Run: ``.venv/bin/python benchmarks/faults.py [--only kill-50 worker-abort ...]``

Each scenario (``tests/faults/fault_helpers.py`` and ``fault_run_helpers.py``, shared with the
test suite) runs a synthetic, numpy-only pbs test in pytest subprocesses (a ``record()`` loop,
4 x 4 cells, K = 5, 80 rollouts; or two tests handing their rollouts to ``pbs_cell.run``,
2 x 2 cells, K = 6, 48 rollouts), injects one fault and compares the result with an
uninterrupted run of the same command. The ``pbs_cell.run`` faults: a native crash at rollout
4 of 6 of a cell (``crash-mid-cell``), a resume after a fresh run with another policy was
killed (``latest-run-resume``), a Ray run resumed with ``--pbs-resume`` (``ray-resume``, a
loopback Ray cluster; needs ``ray``). Printed per fault: the
pytest runs it took, whether it survived (the scenario's own criterion: equal to the
uninterrupted run where the fault did not touch, the fault's rollouts as errors or redone),
rollouts lost (in neither the results nor the errors at the end: must be 0), finished journaled
rollouts that ran again, and the wall and child-process CPU seconds the scenario took.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "faults"))

import fault_helpers
import fault_run_helpers

SCENARIOS = {**fault_helpers.SCENARIOS, **fault_run_helpers.SCENARIOS}

ORDER = [
    "kill-10",
    "kill-50",
    "kill-90",
    "worker-abort",
    "hung-rollout",
    "server-drop",
    "torn-line",
    "readonly-dir",
    "full-disk",
    "crash-mid-cell",
    "latest-run-resume",
    "ray-resume",
]


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", choices=ORDER, default=ORDER)
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="pbs-faults-") as tmp:
        work = Path(tmp)
        started, cpu = time.monotonic(), _children_cpu()
        fault_helpers.baseline(work)
        print(
            f"uninterrupted reference run: {time.monotonic() - started:.1f} s wall, "
            f"{_children_cpu() - cpu:.1f} s CPU",
            flush=True,
        )
        for name in args.only:
            started, cpu = time.monotonic(), _children_cpu()
            outcome = SCENARIOS[name](work)
            rows.append((outcome, time.monotonic() - started, _children_cpu() - cpu))
            print(f"  done {name}", flush=True)
    header = (
        f"{'fault':<46} {'runs':>4} {'survived':>8} {'lost':>4} {'redone':>6} "
        f"{'wall s':>6} {'CPU s':>6}  note"
    )
    print(header)
    print("-" * len(header))
    for outcome, wall, cpu in rows:
        print(
            f"{outcome.fault:<46} {outcome.runs:>4} {'yes' if outcome.survived else 'NO':>8} "
            f"{outcome.lost:>4} {outcome.redone:>6} {wall:>6.1f} {cpu:>6.1f}  {outcome.note}"
        )
    total_lost = sum(o.lost for o, _, _ in rows)
    total_redone = sum(o.redone for o, _, _ in rows)
    failed = [o.fault for o, _, _ in rows if not o.survived]
    print(
        f"\n{total_lost} rollouts lost, {total_redone} redone across the suite; "
        f"not survived: {failed or 'none'}"
    )
    return 0 if total_lost == 0 and total_redone == 0 and not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
