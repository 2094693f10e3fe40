# One place for every command a developer or CI runs. Each target installs what it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install run test compose-test bench lint paper clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/python -m wmr.fast  # compiles the fast simulation path once (about a minute), cached by numba
	touch $(STAMP)

install: $(STAMP)

# The simulated stack (router, simulator, camera, vision, motor bridge, controller, dashboard) until Ctrl-C.
# Flags for `wmr up` go in ARGS, e.g. make run ARGS="--robot r2 --listen tcp/127.0.0.1:7450 --dashboard-port 8090"
run: $(STAMP)
	$(BIN)/wmr up $(ARGS)

# The paper's simulations and experiments, offline (68 runs, 2-4 CPU-minutes), then its
# figures 8-37 beside ours in docs/paper/ (generated, not committed; docs/paper.md explains them).
paper: $(STAMP)
	$(BIN)/wmr campaign run experiments/paper.toml --out runs/paper --force
	$(BIN)/wmr paper-figures runs/paper --out docs/paper

test: $(STAMP)
	$(MAKE) -C firmware test
	$(MAKE) -C firmware sim-test PYTHON=$(abspath $(BIN))/python
	$(BIN)/python -m pytest -n 2 -m "not realtime and not simavr and not compose"
	$(BIN)/python -m pytest -m "realtime and not simavr and not compose"

# docker/compose.yaml's stack built and started for real, under podman (no Docker engine, no
# registry): installs podman & co. as root (docker/podman/host.sh), builds the images (cached),
# then tests/test_compose.py. WMR_COMPOSE_REQUIRED=1 (CI) turns "no container runtime" into a failure.
compose-test: $(STAMP)
	bash docker/podman/host.sh install || [ "$${WMR_COMPOSE_REQUIRED:-0}" != 1 ]
	$(BIN)/python -m pytest -m compose tests/test_compose.py -v --basetemp="$${TMPDIR:-/tmp}/wmr-compose-test"
	@cat runs/compose-test/figures.json 2>/dev/null || true

bench: $(STAMP)
	$(BIN)/python bench/bench_core.py
	$(BIN)/python bench/bench_live.py
	$(BIN)/python bench/bench_serial.py
	$(BIN)/python bench/bench_serial_loop.py
	$(BIN)/python bench/bench_vision.py
	$(BIN)/python bench/bench_dashboard.py
	$(BIN)/python bench/bench_campaign.py
	$(BIN)/python bench/bench_sweep.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis .mypy_cache .ruff_cache
