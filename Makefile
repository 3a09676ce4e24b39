# gesture-edge: every target only calls the package's console entry points.
# `make run` and `make test` create the virtual environment when it is missing.

VENV    ?= .venv
PY      := $(VENV)/bin/python
BIN     := $(VENV)/bin
DATA    ?= ../shared/data
PROFILE ?= profiles/dev-2core.toml
STAMP   := $(VENV)/.installed
EXTRAS  := edge,ros,ros-build,ble,export,dev

.PHONY: venv run test export profile lint clean-venv

venv: $(STAMP)

# Idempotent: rebuilt only when pyproject.toml changes or the stamp is missing.
# torch is installed first by its exact version so pip takes the CPU build from
# this machine's disk and never resolves a CUDA build.
$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check "torch==2.13.0"
	$(PY) -m pip install -q --disable-pip-version-check -e ".[$(EXTRAS)]"
	@if [ -f drivers/ros/interfaces/build.py ]; then $(PY) -m drivers.ros.interfaces.build --venv $(VENV); fi
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/edge-run --profile $(PROFILE) --data $(DATA)

test: $(STAMP)
	$(PY) -m pytest -q

export: $(STAMP)
	$(BIN)/edge-export --data $(DATA)

# Writes profiles/reports/<device name>/{report.md,report.json,*.png} (a minute per setting).
profile: $(STAMP)
	$(BIN)/edge-profile --profile $(PROFILE) --data $(DATA)

lint: $(STAMP)
	$(BIN)/ruff check app edge export firmware_sim drivers tests
	$(BIN)/lint-imports

clean-venv:
	rm -rf $(VENV)
