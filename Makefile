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

.PHONY: demo test install clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[test,all]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/hbvpr demo

test: $(STAMP)
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV) .cache build *.egg-info src/*.egg-info
