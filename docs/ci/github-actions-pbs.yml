# Example GitHub Actions workflow: run the PBS tests on every commit and fail only when the
# commit opens a NEW positional blind spot compared with a committed baseline report.
#
# Copy to .github/workflows/pbs.yml in your project. It assumes:
#   - your PBS tests live in tests/pbs/ and use @pytest.mark.pbs;
#   - a baseline report is committed at pbs-baseline/ (from `pytest tests/pbs --pbs-report=pbs-baseline`);
#   - the policy checkpoint is available to the runner (a path in the repo, or a cache/artifact).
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
      - name: Install
        run: pip install "pytest-pbs[sim,lerobot,report]" pytest-xdist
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
