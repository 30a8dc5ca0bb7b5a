# pytest-pbs: `make demo` runs the main job, `make test` the test suite; both set up .venv/ first.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pbs-setup-done
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test test-fast demo lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml requirements/runtime.txt requirements/dev.txt requirements/lock.txt scripts/setup_venv.sh
	bash scripts/setup_venv.sh

# The whole suite, simulator and slow tests included (CI runs this).
test: setup
	$(PY) -m pytest -n 2 --dist loadgroup -q

# Pure and plugin tests only (seconds).
test-fast: setup
	$(PY) -m pytest -n 2 -q -m "not sim and not slow"

# The main job: pytest --pbs-grid=7 on the bundled example scene and policy.
demo: setup
	bash scripts/demo.sh

lint: setup
	$(VENV)/bin/ruff check pytest_pbs tests benchmarks examples
	$(VENV)/bin/ruff format --check pytest_pbs
	$(VENV)/bin/mypy

clean:
	rm -rf pbs-report .pytest_cache .mypy_cache .ruff_cache
