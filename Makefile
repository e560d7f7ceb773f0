# Two entry points do all the set-up on a fresh machine:
#   make demo   runs the main job (the simulated sweep / navigation demo)
#   make test   runs the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench results venv clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/sipnav demo --out results/demo

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 tests

results: $(STAMP)
	$(BIN)/sipnav lab results

bench: $(STAMP)
	$(BIN)/sipnav bench sim

clean:
	rm -rf $(VENV) results
