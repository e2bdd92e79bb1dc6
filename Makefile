# Two entry points that work on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH_PIN := torch==2.13.0

.PHONY: demo test test-slow bench schema schema-check clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# The CPU wheel of this pin lies on disk; install it first so nothing pulls a CUDA build.
	$(PIP) install -q $(TORCH_PIN)
	$(PIP) install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed $(wildcard training/pyproject.toml)
	$(PIP) install -q -e '.[dev,sim]'
	if [ -f training/pyproject.toml ]; then $(PIP) install -q -e training; fi
	touch $@

demo: $(VENV)/.installed
	mkdir -p build
	$(PY) samples/build_samples.py --out build/props.usda
	$(VENV)/bin/usdfrac process build/props.usda -o build/props.fractured.usda --report build/report.json
	@echo "wrote build/props.fractured.usda and build/report.json"

test: $(VENV)/.installed-dev
	$(PY) -m pytest -q

test-slow: $(VENV)/.installed-dev
	$(PY) -m pytest -q -m slow

bench: $(VENV)/.installed-dev
	$(PY) benchmarks/fracture.py

schema: $(VENV)/.installed-dev
	$(PY) schemas/generate.py

schema-check: $(VENV)/.installed-dev
	$(PY) schemas/generate.py --check

clean:
	rm -rf build $(VENV)
