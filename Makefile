# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# The reference evaluation of the paper's six synchronising controls (and the
# uncontrolled system, law 0) on the sync preset.
demo: $(STAMP)
	$(BIN)/crystalbox evaluate examples/sync.toml --evaluator reference -- 0 'cos(xdot1)' 'cos(xdot0)' '-xdot0' 'sin(xdot1)' '-xdot1' 'sin(xdot0)'

# Every test, the slow end-to-end ones included, on all cores.
test: $(STAMP)
	$(BIN)/python -m pytest -n auto

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
