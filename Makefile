# All set-up happens here so a fresh clone needs only `make test` or `make run`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# JupyterLab reads every file in <app dir>/settings/overrides.d/ as default settings (see environment-notes.md)
LAB_OVERRIDES := $(VENV)/share/jupyter/lab/settings/overrides.d
# The CPU wheel of torch; override for CUDA (see environment-notes.md), e.g. make TORCH_SPEC="torch==2.13.0" ...
TORCH_SPEC ?= torch==2.13.0
HFRL_RUNS_DIR ?= runs
MAIN_NOTEBOOK ?= notebooks/03_arch_comparison.py

.PHONY: setup test run bench readme-tables clean

$(STAMP): pyproject.toml jupyterlab/hfrl.json
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	$(BIN)/python -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (hfrl)" >/dev/null
	mkdir -p $(LAB_OVERRIDES)
	cp jupyterlab/hfrl.json $(LAB_OVERRIDES)/hfrl.json
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	HFRL_PROFILE=smoke $(BIN)/python -m pytest -q tests

# `make run`: notebook 03 at the cpu profile, once per algorithm, for RUN_ENCODERS (and `concat`) × RUN_SEEDS, into
# $(HFRL_RUNS_DIR) with its figures in $(HFRL_RUNS_DIR)/figures (the committed figures/ stay as they are). Each run
# prints a progress line at every periodic evaluation. The committed figures' full set:
#   make run RUN_ENCODERS='["mlp", "fourier", "kan"]' RUN_SEEDS='[0, 1, 2, 3]' RUN_FIGURES=figures
RUN_ENCODERS ?= ["mlp"]
RUN_SEEDS ?= [0]
RUN_ALGORITHMS ?= extended paper
RUN_FIGURES ?= $(HFRL_RUNS_DIR)/figures
run: $(STAMP)
	mkdir -p $(HFRL_RUNS_DIR) $(RUN_FIGURES)
	set -e; for a in $(RUN_ALGORITHMS); do \
	  echo "== notebook 03, $$a algorithm: encoders $(RUN_ENCODERS) + concat, seeds $(RUN_SEEDS)"; \
	  HFRL_FIGURES_DIR=$(RUN_FIGURES) $(BIN)/papermill --no-progress-bar \
	    --stderr-file $(HFRL_RUNS_DIR)/03_$$a.stderr.log $(MAIN_NOTEBOOK) $(HFRL_RUNS_DIR)/03_$$a.ipynb \
	    -p profile cpu -p algorithm $$a -p encoders '$(RUN_ENCODERS)' -p seeds '$(RUN_SEEDS)'; \
	done

bench: $(STAMP)
	$(BIN)/python benchmarks/env_throughput.py

# after rerunning a notebook: copy README's marked results tables again from figures/ (prose stays by hand)
readme-tables: $(STAMP)
	$(BIN)/python -m hfrl.readme_tables --write

clean:
	rm -rf build .pytest_cache
