# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench lint install clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade "pip>=23,<27"

$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -e ".[train,dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m sim_harness.demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m sim_harness.bench

lint: $(STAMP)
	$(VENV)/bin/ruff check gcs_plugin adapters sim_harness models tests
	$(VENV)/bin/mypy gcs_plugin adapters sim_harness models

clean:
	rm -rf $(VENV) build *.egg-info
