# The README's two commands: `make demo` (the main job) and `make test` (the whole test suite).
# Each creates .venv when missing and installs the pinned versions from constraints.txt.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MPLBACKEND := Agg

.PHONY: demo test lint install docs bench clean

$(STAMP): setup.cfg pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip -c constraints.txt
	$(BIN)/python -m pip install -q torch==2.13.0 -c constraints.txt
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev,ray,deploy]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/toolbox regimes --out results

# The CI gates, run first by `make test`: lint (ruff), types (mypy) and the layer contract (import-linter).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy toolbox
	$(BIN)/lint-imports

test: lint
	$(BIN)/python -m pytest -n 2 --dist loadfile tests examples
	TOOLBOX_NOTEBOOK_QUICK=1 $(BIN)/python -m pytest --nbmake notebooks
	$(BIN)/mkdocs build --strict --site-dir /tmp/toolbox-site

docs: $(STAMP)
	$(BIN)/mkdocs build --strict

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) results site
