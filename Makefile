# pytest-pbs: `make demo` runs the main job, `make test` the test suite; both set up .venv/ first.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.pbs-setup-done
LIBERO_STAMP := .venv-libero/.pbs-libero-setup-done
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
# What the libraries cache or keep stays in the venv, not in the home folder: matplotlib's
# config and font cache, Mesa's compiled shaders (software OpenGL), Hugging Face's caches
# (LeRobotDataset loads convert parquet files to arrow files there), libpysal's data folder
# (made when esda is imported).
export MPLCONFIGDIR ?= $(CURDIR)/$(VENV)/.config/matplotlib
export MESA_SHADER_CACHE_DIR ?= $(CURDIR)/$(VENV)/.cache/mesa_shader_cache
export HF_HOME ?= $(CURDIR)/$(VENV)/.cache/huggingface
export XDG_DATA_HOME ?= $(CURDIR)/$(VENV)/.local/share

# The bytecode every process reads, written before the runs (scripts/write_bytecode.py): where
# PYTHONDONTWRITEBYTECODE is set (many CI and container images set it) neither Python nor
# pytest caches any, and every pytest process (the controller, each xdist worker, each
# subprocess test) compiled the package and re-wrote the asserts of every plugin's modules
# (pytest-pbs, xdist, hypothesis, anyio) and test module from source: 0.55 s of CPU each.
# Written again when a source or the venv changes; the files go to the __pycache__ folders.
BYTECODE := $(VENV)/.pbs-bytecode-done
LIBERO_BYTECODE := .venv-libero/.pbs-bytecode-done
SOURCES := $(shell find pytest_pbs examples tests -name '*.py' -not -path '*/__pycache__/*')

$(BYTECODE): $(STAMP) $(SOURCES) scripts/write_bytecode.py
	$(PY) scripts/write_bytecode.py examples tests && touch $@ \
	  || echo "[bytecode] not all written (above)"

$(LIBERO_BYTECODE): $(LIBERO_STAMP) $(SOURCES) scripts/write_bytecode.py
	.venv-libero/bin/python scripts/write_bytecode.py tests/libero examples/libero && touch $@ \
	  || echo "[bytecode] not all written (above)"

.PHONY: setup test test-fast demo mitigate lint clean setup-libero test-libero demo-libero check-install check-install-lerobot
setup: $(STAMP)

$(STAMP): pyproject.toml requirements/runtime.txt requirements/dev.txt requirements/lock.txt scripts/setup_venv.sh
	bash scripts/setup_venv.sh

# The whole suite, simulator, slow, browser and LIBERO tests included (CI runs this).
# PBS_REQUIRE_ALL=1: a test that would skip (no browser, no checkpoint, a missing extra) fails.
# tests/libero runs in its own venv (test-libero); check-install tries the built wheel.
test: setup setup-libero $(BYTECODE)
	$(VENV)/bin/lint-imports
	PBS_REQUIRE_ALL=1 $(PY) -m pytest -n 2 -q --ignore=tests/libero --durations=15
	$(MAKE) check-install
	$(MAKE) test-libero

# LIBERO pins robosuite 1.4.0, the main venv has 1.5.1: it gets its own venv (docs/libero.md).
setup-libero: $(LIBERO_STAMP)

$(LIBERO_STAMP): pyproject.toml requirements/libero.txt scripts/setup_libero.sh
	bash scripts/setup_libero.sh

test-libero: setup-libero $(LIBERO_BYTECODE)
	PBS_REQUIRE_ALL=1 .venv-libero/bin/python -m pytest tests/libero -n 2 -q --durations=10
	PBS_REQUIRE_ALL=1 .venv-libero/bin/python -m pytest examples/libero -n 2 --pbs-grid=3 --pbs-k=2 -q -p no:cacheprovider

# The 7x7 PBS map of the bundled LIBERO policy with a blind spot (trained here,
# examples/libero/README.md; PBS_LIBERO_POLICY picks another);
# PBS_LIBERO_K rollouts per cell (default 4). Report and manifest in pbs-report/libero/.
demo-libero: setup-libero $(LIBERO_BYTECODE)
	bash scripts/demo_libero.sh

# The built wheel, installed (not editable) into a throwaway venv with [sim], runs a user's
# 3x3 PBS test from a temp folder under -n 2 (about 40 s; scripts/check_install.sh).
check-install: setup
	bash scripts/check_install.sh

# The same, then README "Use it in your project" with the LeRobot stack in a second venv and
# the main job from the sdist's examples/ (about 8 min, 7.8 GB while it runs).
check-install-lerobot: setup
	bash scripts/check_install.sh --lerobot

# Pure tests only: no simulator, no slow ones, no test that runs pytest itself (under a minute
# on 2 cores).
test-fast: setup $(BYTECODE)
	$(PY) -m pytest -n 2 -q -m "not sim and not slow"

# The main job: pytest --pbs-grid=7 on the bundled example scene and policy.
demo: setup $(BYTECODE)
	bash scripts/demo.sh

# Uncover -> manifest -> collect -> LoRA fine-tune -> re-evaluate on fresh seeds, on the bundled
# policy (docs/mitigation.md): its original-style demos first (replayed in the fine-tune), then
# `pytest-pbs mitigate` on the example test. MITIGATE_ARGS adds options (e.g. --rounds 2).
MITIGATE_OUT ?= pbs-report
mitigate: setup $(BYTECODE)
	[ -f $(MITIGATE_OUT)/mitigation/original/meta/info.json ] || $(PY) examples/collect_demos.py \
	  --root $(MITIGATE_OUT)/mitigation/original --episodes 150 --seed 1000
	$(VENV)/bin/pytest-pbs mitigate examples/test_bundled_policy.py \
	  --policy examples/checkpoints/act_tabletop --out $(MITIGATE_OUT) \
	  --original $(MITIGATE_OUT)/mitigation/original --scene tabletop --scene-arg image_size=64 \
	  $(MITIGATE_ARGS)

lint: setup
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check pytest_pbs tests benchmarks examples
	$(VENV)/bin/ruff format --check pytest_pbs
	$(VENV)/bin/mypy

clean:
	rm -rf pbs-report .pytest_cache .mypy_cache .ruff_cache $(BYTECODE) $(LIBERO_BYTECODE)
	find pytest_pbs -name __pycache__ -prune -exec rm -rf {} +
