# Two entry points (see README): `make demo` runs the main job, `make test` the tests.
# Both create .venv on a fresh clone: `make demo` installs what the pipeline needs, `make test` adds the dev
# extras (pytest, playwright, moto, s3fs, hypothesis, the postgres and dask integrations: about 50 s more).
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install install-dev demo test ui clean-data

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q torch==2.13.0
	$(VENV)/bin/pip install -q -e .
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(VENV)/bin/pip install -q -e '.[dev]'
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
