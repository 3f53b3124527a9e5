# `make test` works on a fresh clone: it builds .venv (torch first, so that the
# CPU wheel on this machine is used and no multi-GB CUDA build is pulled), then
# installs the project with its test extras and runs pytest.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
TORCH_PIN := $(shell grep -o '"torch==[^"]*"' pyproject.toml | tr -d '"')
STAMP := $(VENV)/.installed

.PHONY: venv test bench demo reproduce clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_PIN)"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# two pytest workers, one test file each at a time (a file's module fixtures are built once): most tests run one
# single-threaded process, so one worker would leave a core idle (measured: 7.0 against 11.3 min).  The 20 slowest
# tests are listed at the end: what the suite's wall time rests on
test: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile --durations=20

# the shipped checkpoints beside the expert, then a short fine-tuning of its own: runs/demo/report.md (about 10 min);
# QUICK=1: pretrain -> PPO -> evaluate from nothing at a toy budget under runs/demo_quick (a few minutes)
demo: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m rl_veteranad.demo $(if $(QUICK),--quick)

# pretrain -> PPO -> evaluate from nothing at the default budgets under runs/reproduce (about 1.5 h)
reproduce: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m rl_veteranad.demo --reproduce

bench: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) benchmarks/env_throughput.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/render_cost.py

clean-venv:
	rm -rf $(VENV)
