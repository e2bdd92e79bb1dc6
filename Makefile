# Two entry points that work on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH_PIN := torch==2.13.0
# Blender's bpy 5 needs Python 3.13: python3.13 on PATH, else a pyenv one.
PYTHON313 ?= $(firstword $(shell python3.13 -c 'import sys; print(sys.executable)' 2>/dev/null) \
             $(wildcard $(HOME)/.pyenv/versions/3.13*/bin/python3.13))
DCC_VENV := .venv-dcc

.PHONY: demo test test-slow test-dcc chromium bench schema schema-check clean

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

$(VENV)/.installed-preview: $(VENV)/.installed
	$(PIP) install -q -e '.[preview]'
	touch $@

demo: $(VENV)/.installed-preview
	mkdir -p build
	$(PY) samples/build_samples.py --out build/props.usda
	$(VENV)/bin/usdfrac process build/props.usda -o build/props.fractured.usda --report build/report.json \
		--report-html build/report.html
	$(VENV)/bin/usdfrac preview build/props.fractured.usda --out build/previews
	$(VENV)/bin/usdfrac select build/props.fractured.usda --variant seed_0
	@echo "wrote build/props.fractured.usda, build/props.fractured.seed_0.usda, build/report.json,"
	@echo "build/report.html and build/previews/"

# The HTML report's test opens it in Debian's chromium: installed here when root, else that test skips.
chromium:
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && apt-get update -q >/dev/null && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null; } || \
		echo "chromium is not installed (apt-get install chromium): the HTML report test will skip"

test: $(VENV)/.installed-dev chromium
	$(PY) -m pytest -q

# Blender round trip: bpy in a venv of its own (it needs Python 3.13 and ships its own USD).
$(DCC_VENV)/.installed:
	@test -n "$(PYTHON313)" || { echo "bpy 5 needs Python 3.13: install it (e.g. pyenv install 3.13) or set PYTHON313"; exit 2; }
	$(PYTHON313) -m venv $(DCC_VENV)
	$(DCC_VENV)/bin/python -m pip install -q --upgrade pip
	$(DCC_VENV)/bin/python -m pip install -q 'bpy>=5,<6'
	touch $@

test-dcc: $(VENV)/.installed-dev $(DCC_VENV)/.installed
	USDFRAC_BLENDER_PYTHON=$(DCC_VENV)/bin/python $(PY) -m pytest -q tests/test_dcc_blender.py

test-slow: $(VENV)/.installed-dev
	$(PY) -m pytest -q -m slow

bench: $(VENV)/.installed-dev
	$(PY) benchmarks/fracture.py

schema: $(VENV)/.installed-dev
	$(PY) schemas/generate.py

schema-check: $(VENV)/.installed-dev
	$(PY) schemas/generate.py --check

clean:
	rm -rf build $(VENV) $(DCC_VENV)
