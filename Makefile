# The two Quick start commands: `make run` and `make test`.
# The interpreter: Python 3.12 where there is one (on PATH or under pyenv),
# else 3.11.  Both are supported; on 3.12 each forked agent is ~0.8 MB smaller
# (immortal objects: fewer copy-on-write pages; docs/architecture.md).
# `PY=python3.11 make ...` picks one; `make clean` before switching a venv.
PY ?= $(shell for p in python3.12 $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12) python3.11 python3; do \
	$$p -c 'import sys; sys.exit(sys.version_info < (3, 11))' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-all test-slow test-multiprocess test-browser test-netns reproduce bench clean

$(STAMP): pyproject.toml
	@test -n "$(PY)" || { echo "need Python 3.11+ (python3.12, python3.11 or python3 on PATH); or PY=/path/to/python make ..."; exit 1; }
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) (Python 3.11+) on PATH; try PY=python3 make ..."; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $(STAMP)

## Set up and run the default job: the emulator on paper-complete (lockstep).
run: $(STAMP)
	$(BIN)/swarm run

## Set up and run the fast test suite.
test: $(STAMP)
	$(BIN)/pytest -q

## Slow, multi-process, browser and namespace suites (CI runs these too).
test-slow: $(STAMP)
	$(BIN)/pytest -q -m slow
test-multiprocess: $(STAMP)
	$(BIN)/pytest -q -m multiprocess
test-browser: $(STAMP)
	$(BIN)/pytest -q -m browser
test-netns: $(STAMP)
	$(BIN)/pytest -q -m netns
test-all: test test-slow test-multiprocess test-browser test-netns

reproduce: $(STAMP)
	$(BIN)/swarm reproduce all

bench: $(STAMP)
	$(BIN)/swarm bench

clean:
	rm -rf $(VENV) runs artifacts .pytest_cache
