# Everyday commands. `make demo` and `make test` each set up .venv themselves.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
# pytest worker processes (pytest-xdist); each test file runs whole on one worker (its module fixtures
# once). 2 fits the 2-core CI machine: most tests wait on servers, simulators and learner processes.
TEST_WORKERS ?= 2

.PHONY: demo test test-fast lint bench clean install

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# torch first, pinned to the local CPU wheel, so that nothing pulls a CUDA build.
$(STAMP): $(PY) pyproject.toml
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e '.[dev,ray]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ftc demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist loadfile

test-fast: $(STAMP)
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist loadfile -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy simulator library_store service

bench: $(STAMP)
	$(PY) benchmarks/bench_plant.py
	$(PY) benchmarks/bench_library.py
	$(PY) benchmarks/bench_scoring.py
	$(PY) benchmarks/bench_training.py --skip-library
	$(PY) benchmarks/bench_control_loop.py --duration 60

clean:
	rm -rf $(VENV) .ftc results
