# Everything runs inside .venv, created on first use, so a fresh machine needs only Python 3.10+ and make.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# Test workers: pytest-xdist processes (the build machine has 2 cores).
JOBS   ?= 2
DEMO_OUT ?= demo_out

.PHONY: install demo test test-fast lint format bench weights clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

install: $(STAMP)

## make demo: the main job on the embedded default data (a synthetic endoscopy sequence, the shipped weights)
demo: $(STAMP)
	$(BIN)/python -m hybrid.demo --out $(DEMO_OUT) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(if $(TRAIN_STEPS),--train-steps $(TRAIN_STEPS))

## make weights: retrain the cpu preset from scratch and re-ship hybrid/weights/ (default.pt, its card, figures)
WEIGHTS_RUN ?= runs/default
weights: $(STAMP)
	$(BIN)/python -m experiments.default_weights --run $(WEIGHTS_RUN)

## make test: the whole test suite (notebooks included); CI runs exactly this
test: $(STAMP)
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -n $(JOBS) --dist worksteal -q --durations=15

## make test-fast: the suite without the tests marked slow (for development; CI runs `make test`)
test-fast: $(STAMP)
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -n $(JOBS) --dist worksteal -q -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check geometry learning hybrid tests benchmarks experiments
	$(BIN)/ruff format --check geometry learning hybrid tests benchmarks experiments

format: $(STAMP)
	$(BIN)/ruff format geometry learning hybrid tests benchmarks experiments

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
