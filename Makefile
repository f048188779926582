# make demo : the main job on the built-in default (creates .venv on first use)
# make test : the whole test suite
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.fdn-installed
PYTEST_ARGS ?=

.PHONY: demo test test-fast bench absrel setup clean

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh $(VENV)
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) -m fdn_cli demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -n 2 $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(PY) -m pytest -n 2 -m "not slow" $(PYTEST_ARGS)

# Speed benchmarks (a few minutes each); `make absrel`, the Abs Rel experiment, trains for 20 minutes
# (benchmarks/__init__.py: the two kinds and their API).
bench: $(STAMP)
	$(PY) -m benchmarks.bench_geometry
	$(PY) -m benchmarks.bench_render
	$(PY) -m benchmarks.bench_nn
	$(PY) -m benchmarks.bench_train
	$(PY) -m benchmarks.bench_export

absrel: $(STAMP)
	$(PY) -m benchmarks.absrel

clean:
	rm -rf $(VENV) demo_out .pytest_cache
