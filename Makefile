# torchppm: `make demo` sets up .venv and runs the main job; `make test` runs the suite.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
# A CPU build of torch keeps the environment small; override with TORCH_SPEC=torch for CUDA.
TORCH_SPEC ?= torch==2.13.0
OUT    ?= out
PYTEST_ARGS ?=

.PHONY: venv demo test test-all bench clean

$(VENV)/.installed: setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[dev,plot,itk,distributed,bench]"
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m torchppm.cli demo --out $(OUT)

test: venv
	$(PY) -m pytest -q $(PYTEST_ARGS)

test-all: venv
	$(PY) -m pytest -q -m "" $(PYTEST_ARGS)

bench: venv
	$(PY) benchmarks/certify.py

clean:
	rm -rf $(OUT) .pytest_cache build *.egg-info
