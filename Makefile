# The two commands of the README's Quick start: `make train` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch is pinned here, not in pyproject: an unpinned torch pulls a CUDA build of several GB. Where the
# package index serves the CUDA build of 2.13.0 too (the public PyPI does on x86_64 Linux), take the CPU
# build from PyTorch's own index: make train TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_PIN := torch==2.13.0
TORCH_INDEX ?=
STAMP := $(VENV)/.installed

.PHONY: install train test test-all comparison clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet $(TORCH_PIN) $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install --quiet -e '.[test,ray]'
	touch $(STAMP)

install: $(STAMP)

# SEED=N trains with that seed (the README's key table names the seed it came from)
SEED ?=

train: $(STAMP)
	$(BIN)/hwattack train --scenario follow $(if $(SEED),--seed $(SEED))

test: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

# docs/comparison.md is the compare.md of this one command (its caption gives budgets, machine,
# versions and wall time); its figures go to docs/img/comparison/. An
# interrupted run continues from COMPARISON_OUT.
COMPARISON_OUT ?= runs/comparison
COMPARISON := compare --algos recurrent-ppo,ppo,a2c,sac,td3,tqc,paper-dqn --attacks beacon,all,switching \
	--seeds 5 --timesteps 200000 --baselines inverse_variance,kalman,kalman_gated,spacing_rate_gated,oracle --workers 2 --out $(COMPARISON_OUT)

comparison: $(STAMP)
	$(BIN)/hwattack $(COMPARISON)
	mkdir -p docs/img/comparison
	cp $(COMPARISON_OUT)/*.png docs/img/comparison/
	# the command as documented writes to the default folder, whichever COMPARISON_OUT ran it
	sed -e 's#](\([a-z]*-[A-Za-z0-9_.-]*\.png\))#](img/comparison/\1)#' \
		-e 's#--out $(COMPARISON_OUT)`#--out runs/comparison`#' $(COMPARISON_OUT)/compare.md > docs/comparison.md

clean:
	rm -rf $(VENV) build *.egg-info
