# One-command set-up on a fresh Debian machine with Python 3.11:
#   make demo   -> sets up .venv and runs the main job
#   make test   -> sets up .venv and runs the test suite
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
export RERUN_ANALYTICS ?= 0
export PYTHONUNBUFFERED := 1

.PHONY: setup demo test bench default-model clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch is pinned to the CPU build 2.13.0 (pyproject.toml); no CUDA wheels are pulled.
	$(BIN)/python -m pip install -q -e '.[test]'
	@$(BIN)/python -c "import open3d" 2>/dev/null || { \
	  echo "open3d needs libusb-1.0-0: installing it with apt-get"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; }; }
	$(BIN)/python -c "import open3d, rerun, torch; assert torch.__version__ == '2.13.0+cpu', torch.__version__"
	@touch $(STAMP)

demo: setup
	$(BIN)/workbench episode --task split

test: setup
	$(BIN)/python -m pytest

# The speed benchmarks (each prints ratios measured in one run); the other scripts in benchmarks/
# analyse result rows or end states and take their inputs as arguments (see each one's --help).
SPEED_BENCH := sim rasterizer fitting dynamics inner_loop planner twin_startup
bench: setup
	for b in $(SPEED_BENCH); do $(BIN)/python benchmarks/bench_$$b.py || exit 1; done

# Re-create the shipped checkpoint from scratch (about 25 min on 2 cores).
default-model: setup
	$(BIN)/workbench collect --recipe recipes/default-model.toml --resume
	$(BIN)/workbench splat data/default-model/rgbd --recipe recipes/default-model.toml --set splat.workers=2 --resume
	$(BIN)/workbench train data/default-model/gs --recipe recipes/default-model.toml --resume
	$(BIN)/python scripts/install_default_model.py runs/default-model/checkpoints/best.safetensors

clean:
	rm -rf $(VENV) .pytest_cache
