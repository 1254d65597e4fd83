# Two commands a new user needs: `make demo` and `make test`. Each creates .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
SCENARIO ?= configs/sim1_natural_tracking.toml
OUT ?= runs/demo

.PHONY: demo test lint bench clean venv

$(BIN)/swarm: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(BIN)/swarm

venv: $(BIN)/swarm

demo: $(BIN)/swarm
	$(BIN)/swarm run $(SCENARIO) --out $(OUT)

test: $(BIN)/swarm
	$(BIN)/ruff check swarm gateways tests benchmarks
	$(BIN)/python -m pytest

bench: $(BIN)/swarm
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) runs .pytest_cache
