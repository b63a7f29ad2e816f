# One-command entry points (see README). Everything lives in .venv; nothing is installed by hand.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
export DRJIT_CACHE_DIR ?= $(CURDIR)/.cache/drjit
export GHUM_DR_CACHE ?= $(HOME)/.cache/ghum_dr

.PHONY: setup demo test test-fast bench bench-all assets clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(PYTHON) $(VENV)
	touch $@

demo: setup
	$(BIN)/ghum-dr demo --out out/demo

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

bench: setup
	$(BIN)/python benchmarks/bench_model.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_fit.py --out benchmarks/results

# Every benchmark (tens of minutes on 2 cores; bench_register needs a world in out/world)
bench-all: bench
	$(BIN)/python benchmarks/bench_world.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_synth.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_prior.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_train.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_register.py --out benchmarks/results --world out/world
	$(BIN)/python benchmarks/bench_register_fusion.py --out benchmarks/results --world out/world

assets: setup
	$(BIN)/python -m ghum_dr.template.build

clean:
	rm -rf $(VENV) .cache out
