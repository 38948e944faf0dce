# The two commands of the README: `make demo` and `make test`. Both set up everything from nothing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SHARED := $(abspath ../shared)
ifneq ($(wildcard $(SHARED)/models),)
export HBVPR_MODELS ?= $(SHARED)/models
endif
ifneq ($(wildcard $(SHARED)/data),)
export HBVPR_DATA ?= $(SHARED)/data
endif
ifneq ($(wildcard $(SHARED)/golden),)
export HBVPR_GOLDEN ?= $(SHARED)/golden
endif
export HBVPR_CACHE ?= $(abspath .cache/hbvpr)
export NUMBA_CACHE_DIR ?= $(abspath .cache/numba)

.PHONY: demo test test-boundscheck test-aarch64 install clean fuzz lce-venv chromium

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[test,all]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/hbvpr demo

LCE_VENV := .venv-lce
LCE_STAMP := $(LCE_VENV)/.installed
export HBVPR_LCE_PYTHON ?= $(abspath $(LCE_VENV)/bin/python)

test: $(STAMP) $(LCE_STAMP) chromium
	$(BIN)/lint-imports
	$(BIN)/python -m pytest
	$(MAKE) test-boundscheck

# LCE's own interpreter for the export test: its 0.16 wheels need numpy < 2, so it gets its own venv.
$(LCE_STAMP):
	$(PY) -m venv $(LCE_VENV)
	$(LCE_VENV)/bin/pip install -q 'numpy<2' 'larq-compute-engine==0.16.0'
	touch $(LCE_STAMP)

lce-venv: $(LCE_STAMP)

# Headless Chromium for the HTML-report tests (tests/report): found on the PATH, else the Debian package
# `chromium` installed with apt-get when running as root; otherwise the browser tests skip, saying so.
chromium:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	command -v google-chrome >/dev/null 2>&1 || \
	{ if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; } || \
	    echo "make: could not install chromium: the report browser tests will skip"; \
	  else echo "make: no Chromium and not root: the report browser tests will skip"; fi; }

# Golden bit-exactness with numba's bounds checks on: every golden test (all 7 models x 11 inputs, both
# kernel paths, 1 and 2 threads, intermediates, describe), its own numba cache (bounds-checked code must
# not mix with the normal cache). About 90 s on 2 cores with an empty cache.
test-boundscheck: $(STAMP)
	NUMBA_BOUNDSCHECK=1 NUMBA_CACHE_DIR=$(abspath .cache/numba-boundscheck) $(BIN)/python -m pytest \
		tests/engine/test_engine_lce_golden.py

# The golden bit-exactness suite on emulated aarch64 (Debian arm64 root under qemu-user, built once under
# .cache/aarch64/), once with NUMBA_CPU_NAME=cortex-a72 and once with the default generic build. Needs root.
# Not part of `make test`: it takes far longer than 15 minutes (docs/engine.md, "aarch64 (emulated)").
test-aarch64:
	bash tools/aarch64/run.sh

# Coverage-guided fuzzing of the readers (atheris) for FUZZ_SECONDS; prints cases/s. FUZZ_TARGET: hbvpr,
# tflite, gt, image or all. Crashing inputs are written as crash-* in the current folder.
FUZZ_SECONDS ?= 60
FUZZ_TARGET ?= all
fuzz: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[fuzz]'
	OPENCV_LOG_LEVEL=OFF $(BIN)/python tests/fuzz/atheris_readers.py $(FUZZ_TARGET) $(FUZZ_SECONDS)

clean:
	@if [ -d .cache/aarch64 ] && [ "$$(id -u)" = 0 ]; then bash tools/aarch64/run.sh unmount; fi  # no mount under rm
	rm -rf $(VENV) $(LCE_VENV) .cache .import_linter_cache build *.egg-info src/*.egg-info
