# Every target creates .venv and installs the project on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-thesis bench-real lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m robotd.demo

# Three workers, one test file each (--dist loadfile keeps a module's fixtures in one
# process). On 2 cores a third fills the time the tests wait on sockets, timeouts and
# processes of their own (a quarter of two workers' time): 11.4 -> 9.2 min, same session.
# Every process's OpenMP (faiss), OpenBLAS and OpenCV pools at one thread: three workers
# and their subprocesses already fill both cores, and idle pool threads spin on, taking
# the CPU from the others: 7.2 -> 6.3 min wall, 24 % less CPU, same session, twice each.
TEST_THREADS := OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 OPENCV_FOR_THREADS_NUM=1
test: $(STAMP)
	$(TEST_THREADS) $(BIN)/python -m pytest -q -n 3 --dist loadfile

bench: $(STAMP)
	$(BIN)/python -m bench.run

bench-thesis: $(STAMP)
	$(BIN)/python -m bench.run --thesis

bench-real: $(STAMP)
	$(BIN)/python -m bench.run --real

lint: $(STAMP)
	$(BIN)/pip install --quiet -e '.[dev]'
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV) build *.egg-info
