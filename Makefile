# The two Quick start commands: `make run` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-all test-slow test-multiprocess test-browser test-netns reproduce bench clean

$(STAMP): pyproject.toml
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
