# ddscbf-gp — every target bootstraps .venv itself.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.stamp-setup
PYTEST_ARGS ?=
# pytest-xdist workers of `make test` / `make test-fast` (one per core; --dist loadfile keeps a module's
# fixtures, e.g. the report build of tests/reports/test_report.py, in one worker); TEST_WORKERS=0 runs in-process
TEST_WORKERS ?= $(shell nproc 2>/dev/null || echo 2)
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

.PHONY: setup test test-fast lint report record bench study docs clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[dev,gym,sweep,docs]"
	-$(BIN)/rerun analytics disable >/dev/null 2>&1
	touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q --durations=12 $(XDIST) $(PYTEST_ARGS)

test-fast: setup
	$(BIN)/python -m pytest -q $(XDIST) -m "not statistical and not slow" $(PYTEST_ARGS)

lint: setup
	$(BIN)/ruff format --check ddscbf_gp verification reports tests examples
	$(BIN)/ruff check ddscbf_gp verification reports tests examples
	$(BIN)/mypy

report: setup
	$(BIN)/python -m reports.build $(if $(FRESH),--fresh,) $(if $(REPORT_SIZE),--size $(REPORT_SIZE),)

record: setup
	$(BIN)/python -m reports.build --only record

# The long studies: the data-efficiency study, a resumable Dask sweep (STUDY=quick for the reduced grid;
# SCHEDULER=tcp://host:8786 or WORKERS=N to choose the cluster), then the report with --study: it also computes the
# long report units (10⁶-transition logs, the K = 5000 margin price; cached, so resumable) and reads
# reports/out/study. A plain `make report` reads all of these when present and builds reduced versions otherwise.
STUDY_FILE = reports/sweeps/data-efficiency$(if $(filter quick,$(STUDY)),-quick,).toml
study: setup
	$(BIN)/ddscbf-gp sweep $(STUDY_FILE) --out reports/out/study --resume $(if $(SCHEDULER),--scheduler $(SCHEDULER),) $(if $(WORKERS),--workers $(WORKERS),)
	$(BIN)/python -m reports.build --study $(if $(REPORT_SIZE),--size $(REPORT_SIZE),)

bench: setup
	$(BIN)/python -m reports.bench

# The docs site (MkDocs Material + mkdocstrings) into _site/ (git-ignored); --strict: a broken link fails.
docs: setup
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --clean

clean:
	rm -rf reports/out
