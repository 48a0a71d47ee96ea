# Every target sets up .venv itself: torch==2.13.0 first (the CPU build on local disk; a looser
# range would pull a CUDA build), then the robot's client (client/, a distribution of its own, which
# the service depends on), then the project with its extras.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: venv demo test lint bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml client/pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ./client
	$(PY) -m pip install --quiet -e '.[sim,dev,text]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/clare demo

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)
	$(PY) -m benchmarks

clean:
	rm -rf $(VENV) .pytest_cache .clare
