# `make test` and `make demo` set themselves up on a fresh machine: a virtual environment from the
# pinned requirements.txt and Debian's libllvm19 for Mitsuba's LLVM backend.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test llvm native benchmark benchmark-renderer contact-sheet clean-venv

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
	$(PY) benchmarks/benchmark_renderer.py

benchmark-renderer: $(STAMP) llvm
	$(PY) benchmarks/benchmark_renderer.py

# One variant of every scene family, noisy (16 spp) and reference, as PNG contact sheets in docs/.
contact-sheet: $(STAMP) llvm
	$(PY) make_dataset.py --outputDir=out/contact_sheet --families=cornell,studio,caustics,textured,clutter,gallery \
		--variants=1 --firstVariant=7 --spp=16 --referenceSpp=1024 --width=160 --height=120
	$(PY) contact_sheet.py --output=docs/contact_sheet_noisy.png out/contact_sheet/input/*.exr
	$(PY) contact_sheet.py --output=docs/contact_sheet_reference.png out/contact_sheet/gt/*.exr

clean-venv:
	rm -rf $(VENV)
