# The two commands a new user types:  make demo   and   make test
# Both create .venv in the repo root on first use and install into it, torch==2.13.0 first
# (the CPU build on this machine's disk; a bare `torch` would pull a CUDA build of several GB),
# then this package with both extras in one step: data (data_gen: Embree, trimesh, Dask, ...)
# and test (pytest, ruff, the numerical references). `pip install tctorch` alone is the toolkit.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Reinstall when the package metadata or the native sources change (the extension modules are
# compiled at install time).
INSTALL_INPUTS := pyproject.toml $(wildcard setup.py MANIFEST.in) $(wildcard tctorch/core/csrc/*.[ch] data_gen/csrc/*.[ch])

.PHONY: demo test bench clean

$(STAMP): $(INSTALL_INPUTS)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[data,test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tcgen demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --durations=20

bench: $(STAMP)
	$(PY) -m benchmarks.run_all

clean:
	rm -rf $(VENV) out build tctorch/core/_kernels*.so data_gen/_raycast_kernels*.so
