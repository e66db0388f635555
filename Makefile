# `make test` and `make demo` set themselves up on a fresh machine: a virtual environment from the
# pinned requirements.txt and Debian's libllvm19 for Mitsuba's LLVM backend.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test llvm native benchmark clean-venv

$(STAMP): requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $(STAMP)

llvm:
	@scripts/ensure_libllvm19.sh > /dev/null

# The native kernel-application op (optional at run time: the XLA implementation is the fallback).
native: $(STAMP)
	TF_CPP_MIN_LOG_LEVEL=3 $(PY) native/build.py

test: $(STAMP) llvm native
	$(PY) -m pytest -q tests

benchmark: $(STAMP) llvm native
	$(PY) benchmarks/benchmark_network.py

clean-venv:
	rm -rf $(VENV)
