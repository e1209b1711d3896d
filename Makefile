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

# Debian's chromium for the report browser test; installs it where missing, never fails the build.
.PHONY: chromium
chromium:
	@command -v chromium >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } >/dev/null 2>&1 || echo "chromium not installed: the browser tests will skip"

test: $(STAMP_TEST) chromium
	MPLBACKEND=Agg $(PY) -m pytest -q -W error::pipeline.errors.PipelineWarning tests

bench: $(STAMP_TEST)
	MPLBACKEND=Agg $(PY) -m pytest -q -s tests/benchmarks -p no:cacheprovider -o testpaths=tests/benchmarks -o norecursedirs= -o python_files='bench_*.py'

lint: $(STAMP_TEST)
	$(VENV)/bin/ruff check pipeline tests

example: $(STAMP)
	$(VENV)/bin/fes simulate --cohort example --out datasets/example --seed 1

clean:
	rm -rf $(OUT) .pytest_cache
