# Every target bootstraps .venv itself, so a fresh clone needs nothing but python3 (>= 3.11).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
STAMP_TEST := $(VENV)/.installed-test
OUT    ?= out

.PHONY: run test bench lint clean example

.venv/bin/python:
	$(PYTHON) -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@ $(STAMP)

run: $(STAMP)
	MPLBACKEND=Agg $(VENV)/bin/fes run datasets/example --out $(OUT)
	@echo "Reports: $(OUT)/reports/index.html   Rerun recordings: $(OUT)/rerun/"

# Installs nothing outside .venv: the report browser test finds Chromium where it is installed
# and otherwise skips with one line. TEST_WORKERS pytest-xdist processes, each test file on one
# worker (its module fixtures are built once; the two kill tests' files on the same one), the
# slowest files first (tests/conftest.py: SLOW_FIRST, SAME_WORKER); TEST_WORKERS=0 for a serial run.
TEST_WORKERS ?= 2
test: $(STAMP_TEST)
	MPLBACKEND=Agg $(PY) -m pytest -q -W error::pipeline.errors.PipelineWarning -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder tests

bench: $(STAMP_TEST)
	MPLBACKEND=Agg $(PY) -m pytest -q -s tests/benchmarks -p no:cacheprovider -o testpaths=tests/benchmarks -o norecursedirs= -o python_files='bench_*.py' -o timeout=1800

lint: $(STAMP_TEST)
	$(VENV)/bin/ruff check pipeline tests

example: $(STAMP)
	$(VENV)/bin/fes simulate --cohort example --out datasets/example --seed 1

clean:
	rm -rf $(OUT) .pytest_cache
