# leafpipe: the two commands a new user needs are `make render` and `make test` (`make test-fast`
# leaves out the tests marked slow).
SHELL := /bin/bash
PYTHON_BOOT ?= $(shell bash tools/find_python.sh)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.leafpipe-installed
SHOT ?= scenes/default.yaml
RENDER_DIR ?= renders/garden
RENDER_ARGS ?=

.PHONY: setup render test test-fast docs bench assets device-bundle clean

setup: $(STAMP)
	@bash tools/ensure_llvm.sh

$(STAMP): pyproject.toml
	@test -n "$(PYTHON_BOOT)" || { echo "make setup: Python 3.12 not found (set PYTHON_BOOT=/path/to/python3.12)" >&2; exit 2; }
	@test -x $(PY) || $(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

render: setup
	$(VENV)/bin/leafpipe render $(SHOT) --out $(RENDER_DIR) $(RENDER_ARGS)
	$(VENV)/bin/leafpipe preview $(RENDER_DIR) -o $(RENDER_DIR)/preview

test: setup
	$(PY) -m pytest -n 2 -q

test-fast: setup
	$(PY) -m pytest -n 2 -q -m "not slow"

docs: setup
	$(VENV)/bin/leafpipe docs --out docs/config-reference.md

assets: setup
	$(VENV)/bin/leafpipe asset tree --species maple --seed 3 --depth 6 --leaves-per-tip 20 -o scenes/assets/maple.ply
	$(VENV)/bin/leafpipe asset tree --species oak --seed 3 --depth 6 --leaves-per-tip 20 -o scenes/assets/oak.ply
	$(VENV)/bin/leafpipe asset tree --species birch --seed 3 --depth 8 --leaves-per-tip 24 -o scenes/assets/birch.ply

bench: setup
	$(VENV)/bin/leafpipe bench sim --leaves 1000000 --frames 48 --json

device-bundle: setup
	$(PY) tools/device_bundle.py --out .devcarry

clean:
	rm -rf $(VENV) build *.egg-info
