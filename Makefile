# The two commands a new user types:  make demo   and   make test
# Both create .venv in the repo root on first use and install into it, torch==2.13.0 first
# (the CPU build on this machine's disk; a bare `torch` would pull a CUDA build of several GB).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tcgen demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --durations=20

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

clean:
	rm -rf $(VENV) out
