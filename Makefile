# Two commands set up a fresh machine: `make demo` and `make test`.
# BLENDER picks the bpy wheel: 5.0 (default, .venv), 4.5 (LTS), 5.2 (LTS) or 5.3, each in .venv-$(BLENDER).
BLENDER ?= 5.0
ifeq ($(BLENDER),5.0)
VENV ?= .venv
REQUIREMENTS ?= requirements.txt
else
VENV ?= .venv-$(BLENDER)
REQUIREMENTS ?= requirements-$(BLENDER).txt
endif
PYTHON_VERSION := $(if $(filter 4.5 5.0,$(BLENDER)),3.11,$(if $(filter 5.2 5.3,$(BLENDER)),3.13))
ifeq ($(PYTHON_VERSION),)
$(error BLENDER=$(BLENDER) is not supported; use 4.5, 5.0, 5.2 or 5.3)
endif
# Empty: python$(PYTHON_VERSION) on PATH, pyenv's, a cached build, or built from Debian's source package.
PYTHON ?=
PYTHON_CACHE ?= $(HOME)/.cache/sh_probes/python-$(PYTHON_VERSION)
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: venv demo lint test test-core bench package browser three-demo clean

venv: $(VENV)/.installed

$(VENV)/.installed: $(REQUIREMENTS) requirements-distributed.txt requirements-lint.txt scripts/check_system_libs.sh scripts/bootstrap_python.sh
	@scripts/check_system_libs.sh
	@if [ ! -x $(PY) ]; then \
	  python="$(PYTHON)"; \
	  [ -n "$$python" ] || python="$$(scripts/bootstrap_python.sh $(PYTHON_VERSION) $(PYTHON_CACHE))" || exit 1; \
	  echo "$$python -m venv $(VENV)"; \
	  "$$python" -m venv $(VENV) || exit 1; \
	fi
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r $(REQUIREMENTS)
	$(PY) -c "import bpy, numpy, OpenEXR; print('sh_probes venv: Blender', bpy.app.version_string)"
	touch $@

demo: venv
	$(PY) -m sh_probes_addon demo --out out

lint: venv
	$(PY) -m ruff check --no-cache .

test: lint
	$(PY) -m pytest $(PYTEST_ARGS)

test-core: venv
	$(PY) -m pytest -m "not blender" $(PYTEST_ARGS)

bench: venv
	$(PY) benchmarks/sh_core.py

package: venv
	$(PY) scripts/package.py --out dist

browser:
	bash scripts/setup_browser.sh

three-demo: venv
	$(PY) scripts/three_demo.py --screenshot docs/three_demo.png

clean:
	rm -rf $(VENV) .venv .venv-4.5 .venv-5.2 .venv-5.3 dist out .pytest_cache clients/three/node_modules
