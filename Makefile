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

# The main job on the embedded default: the GP search of the paper's sync preset with
# an embedded Zenoh router and one worker per core (it stops once laws reach Γ1 = 0);
# the analysis service then receives the final front over Zenoh and writes
# runs/demo/analysis/report.md with its figures.
demo: $(STAMP)
	$(BIN)/crystalbox run examples/sync.toml --out runs/demo --analyze

# Every test, the slow end-to-end ones included, on all cores.
test: $(STAMP)
	$(BIN)/python -m pytest -n auto

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
