# `make test` works on a fresh clone: it builds .venv (torch first, so that the
# CPU wheel on this machine is used and no multi-GB CUDA build is pulled), then
# installs the project with its test extras and runs pytest.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
TORCH_PIN := $(shell grep -o '"torch==[^"]*"' pyproject.toml | tr -d '"')
STAMP := $(VENV)/.installed

.PHONY: venv test bench demo clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_PIN)"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -q

# pretrain -> PPO -> evaluate under runs/demo (about 20 min); QUICK=1: a few-minute version under runs/demo_quick
demo: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m rl_veteranad.demo $(if $(QUICK),--quick)

bench: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) benchmarks/env_throughput.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/render_cost.py

clean-venv:
	rm -rf $(VENV)
