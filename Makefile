VENV ?= .venv
PY := $(VENV)/bin/python
export OMP_NUM_THREADS ?= 2
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: venv demo test bench up

venv:
	scripts/setup.sh $(VENV)

## install + main job: train focused and unfocused policies on the synthetic task, compare, draw
demo: venv
	$(PY) -m cbfocus.demo --out outputs/demo

## install + tests
test: venv
	$(PY) -m pytest -q

## the whole stack on loopback, in the foreground (Ctrl-C stops it)
up: venv
	$(PY) -m services.launch

bench: venv
	$(PY) bench/policy_latency.py
	$(PY) bench/act_latency.py
	$(PY) bench/experts.py
