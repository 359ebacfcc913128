# flowpro-data: two commands on a fresh machine.
#   make demo   create .venv (Python 3.12), install everything, run the end-to-end demo on the simulator
#   make test   create .venv if needed, run the whole test suite
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# pyenv honours .python-version (3.12); fall back to any python3.12 on PATH.
PYTHON312 ?= $(shell command -v python3.12 2>/dev/null || (pyenv which python3.12 2>/dev/null) || echo python3.12)
DEMO_OUT ?= demo_out

.PHONY: venv demo test lint bench-ingest clean

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,distributed]"
	@touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m flowpro_data.demo --out $(DEMO_OUT)

test: venv
	CI=1 HF_HUB_OFFLINE=1 $(PY) -m ruff check flowpro_data tests bench
	CI=1 HF_HUB_OFFLINE=1 $(PY) -m pytest -q -p no:cacheprovider

lint: venv
	$(PY) -m ruff check flowpro_data tests bench
	$(PY) -m ruff format --check flowpro_data tests bench

bench-ingest: venv
	$(PY) -m bench.ingest.bench_ingest

clean:
	rm -rf $(DEMO_OUT) .pytest_cache
