# Kinemetric: every target creates .venv when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: install serve demo test test-fast lint fmt bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/kinemetric serve --host $(HOST) --port $(PORT)

# 70 synthetic clips, imported and trained on a server at HOST:PORT (started when none answers)
demo: $(STAMP)
	$(BIN)/kinemetric demo --url http://$(HOST):$(PORT)

test: lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# the edit-test loop: no browser, no Postgres, no server processes, nothing slow (markers set by
# tests/markers.py from what each test uses); PYTEST_ARGS narrows it, e.g. PYTEST_ARGS=tests/kinemetric
FAST_MARKERS := not (browser or postgres or server or slow)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "$(FAST_MARKERS)" $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "test-fast: no test selected by -m '$(FAST_MARKERS)' $(PYTEST_ARGS)" >&2; exit 1; fi; \
	exit $$rc

lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy

fmt: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

bench: $(STAMP)
	$(BIN)/python -m bench.features

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
