# The two commands of the README: `make demo` and `make test`. Both create the environment first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.splatkit-installed

.PHONY: env demo test lint lab notebooks bench clean

env: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh "$(PY)" "$(VENV)"
	touch $(STAMP)

demo: env
	$(BIN)/splatkit demo --out runs/demo

# pytest exits 5 when it collected no test: that is a failure of the suite, not a pass.
test: env
	@$(BIN)/python -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

# ruff on everything Python; mypy on the library (lenient settings in pyproject.toml).
lint: env
	$(BIN)/ruff check splatkit tests notebooks/make_notebooks.py
	$(BIN)/mypy splatkit

lab: env
	$(BIN)/jupyter lab --notebook-dir=notebooks

# Every notebook in full mode (figures to figures/, executed copies to notebooks/executed/). Starts from
# the runs of the README's suite benchmark in runs/suite when they exist (SPLATKIT_SUITE_RUNS).
notebooks: env
	MPLBACKEND=agg $(BIN)/python notebooks/make_notebooks.py --execute notebooks/executed

bench: env
	$(BIN)/splatkit bench raster --json benchmarks/results/raster.json

clean:
	rm -rf $(VENV) runs
