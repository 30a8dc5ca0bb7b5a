# Example GitHub Actions workflow: run the PBS tests on every commit and fail only when the
# commit opens a NEW positional blind spot compared with a committed baseline report.
#
# Copy to .github/workflows/pbs.yml in your project. It assumes:
#   - your PBS tests live in tests/pbs/ and use @pytest.mark.pbs;
#   - the baseline is committed at pbs-baseline/: the <stem>.report.json file of each pbs test from
#     one run (`pytest tests/pbs --pbs-report=pbs-report`, then copy pbs-report/*.report.json into
#     pbs-baseline/). Commit only those files: the report folder also holds the rollout journals
#     (<stem>.journal/, one file per worker process) and lock files, which are not part of it;
#   - a pbs test missing from the baseline is reported "not gated: no baseline entry"
#     (add --pbs-baseline-strict to fail it instead);
#   - the policy checkpoint is available to the runner (a path in the repo, or a cache/artifact);
#     pytest-pbs's own bundled policy comes with its sdist (README "Use it in your project").
# Only the LeRobot part needs the `lerobot` extra; a remote policy (openpi server) needs `remote`.
name: positional blind spots
on: [push, pull_request]
jobs:
  pbs:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Headless OpenGL for MuJoCo's offscreen rendering (Mesa's EGL, CPU)
        run: sudo apt-get update && sudo apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri
      # In this order (README "Use it in your project"): lerobot 0.4.4's metadata pins torch<2.11,
      # which excludes the torch 2.14.1 it runs with; the `lerobot` extra brings that torch and
      # what lerobot imports, then lerobot itself goes in without its dependency metadata.
      - name: Install
        run: |
          python -m pip install -U pip
          pip install "pytest-pbs[sim,lerobot,report]" pytest-xdist
          pip install --no-deps lerobot==0.4.4
      - name: PBS gate against the committed baseline
        env:
          MUJOCO_GL: egl
        run: >
          pytest tests/pbs -n auto
          --pbs-baseline=pbs-baseline
          --pbs-compare-fail=fr:+0.05
          --pbs-report=pbs-report
          --junitxml=pbs-report/junit.xml
      - name: Keep the report (HTML heatmaps, rollout log, demo manifest)
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: pbs-report
          path: pbs-report/
