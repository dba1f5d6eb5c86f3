# The README's commands. `make demo` and `make test` install everything on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean

install: $(STAMP)

# torch==2.13.0 goes first: the package's looser torch range would otherwise pull a CUDA build.
# The ray, clip and vlm extras are installed so that the tests cover `unveiler eval --backend ray`
# and the clip and vlm selectors.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,ray,clip,vlm]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/unveiler demo --episodes 6 --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The gate .ci/run applies before the tests: ruff (lint and format) and mypy (strict for core/ and
# perception/, checked elsewhere), configured in pyproject.toml.
lint: $(STAMP)
	$(BIN)/ruff check unveiler tests benchmarks baselines examples
	$(BIN)/ruff format --check unveiler tests benchmarks baselines examples
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m pytest -q benchmarks --benchmark-only --benchmark-columns=min,median,mean,max,rounds

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .benchmarks runs
