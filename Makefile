# The two commands a fresh machine needs: `make reproduce` (the study) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# One pytest worker per core (at most 4), each test file whole on one worker so its module
# fixtures are built once, the longest files first (tests/conftest.py's LONGEST_FIRST): 7 min 24 s
# against 11 min 12 s serial on the 2-core AMX VM; on the 2-core AVX2 VM 14 min 2 s, 15 min 22 s
# before the longest-first order, 10 min 9 s for the 1025 tests of 2026-12-18 (.ci/run on a fresh
# clone of f6d70ce, idle) and 9 min 10 s for 1103 at 209a0a2 the same day. `make test
# TEST_PARALLEL=` runs it serially.
TEST_PARALLEL ?= -n auto --maxprocesses 4 --dist loadfile --no-loadscope-reorder

.PHONY: venv test reproduce bench bench-quick clean

$(STAMP): pyproject.toml
	@bash scripts/ensure-gl.sh
	@bash scripts/ensure-chromium.sh
	@command -v $(PY) >/dev/null || { echo "need $(PY) (3.10+)"; exit 2; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	@touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	@bash scripts/ensure-chromium.sh
	$(BIN)/python -m pytest -q $(TEST_PARALLEL)

reproduce: $(STAMP)
	$(BIN)/pih reproduce --preset paper --out results/

bench: $(STAMP)
	$(BIN)/python bench/run.py

bench-quick: $(STAMP)
	$(BIN)/python bench/run.py --quick

clean:
	rm -rf $(VENV) .pytest_cache
