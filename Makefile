# Two entry points (see README): `make demo` runs the main job, `make test` the tests.
# Both create .venv on a fresh clone: `make demo` installs what the pipeline needs, `make test` adds the dev
# extras (pytest, playwright, moto, s3fs, hypothesis, the postgres and dask integrations: about 50 s more).
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install install-dev demo test ui clean-data

# uv installs, about seven times faster than pip here (the pipeline's dependencies: 21 s against 148 s). torch
# 2.13.0 is the CPU build in pip's find-links folder (PIP_FIND_LINKS, /opt/wheels): uv takes that wheel alone
# from there and nowhere else (--no-index --no-deps: never PyPI's multi-GB CUDA build), then installs the rest,
# torch's own dependencies included, pinned to it. Where uv cannot be had or fails, pip installs the same.
WHEELS ?= $(or $(PIP_FIND_LINKS),/opt/wheels)
UV = $(VENV)/bin/uv pip install -q --compile-bytecode --python $(PY)
UV_INSTALL = $(UV) torch==2.13.0

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q uv || true
	$(UV) --no-index --no-deps --find-links $(WHEELS) torch==2.13.0 || $(VENV)/bin/pip install -q torch==2.13.0
	$(UV_INSTALL) -e . || $(VENV)/bin/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(UV_INSTALL) -e '.[dev]' || $(VENV)/bin/pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed

install-dev: $(VENV)/.installed-dev

demo: install
	$(PY) -m assets_defs.main_job --data data

test: install-dev
	$(PY) -m pytest -q -x tests

ui: install
	mkdir -p data/dagster_home
	DAGSTER_HOME=$(abspath data/dagster_home) $(VENV)/bin/dagster dev -w workspace.yaml

clean-data:
	rm -rf data/raw data/truth data/outputs
