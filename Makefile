VENV ?= .venv
PY := $(VENV)/bin/python
export OMP_NUM_THREADS ?= 2
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: venv sim-setup demo test bench bench-denoiser up

venv:
	scripts/setup.sh $(VENV)

## SAPIEN's CPU Vulkan driver: Mesa lavapipe unpacked into ${CBF_CACHE:-.cache}/vulkan (apt-get, once;
## skipped when VK_ICD_FILENAMES names a driver). Importing cbfocus.sim.tasks only points Vulkan at it;
## demo and up never start the simulator.
sim-setup:
	@if [ -z "$$VK_ICD_FILENAMES" ]; then scripts/setup_vulkan.sh > /dev/null; fi

## install + main job: train focused and unfocused policies on the synthetic task, compare, draw
demo: venv
	$(PY) -m cbfocus.demo --out outputs/demo

## install + tests
test: venv sim-setup
	$(PY) -m pytest -q

## the whole stack on loopback, in the foreground (Ctrl-C stops it)
up: venv
	$(PY) -m services.launch

bench: venv sim-setup
	$(PY) bench/policy_latency.py
	$(PY) bench/act_latency.py
	$(PY) bench/experts.py
	$(PY) bench/synthetic_steps.py
	$(PY) bench/composition_expert.py

## the denoiser study: expert demonstrations of the CubeOutAndIn family -> graphs -> candidates (about 1 h on 2 cores)
DATA ?= data
bench-denoiser: venv sim-setup
	$(PY) -m cbfocus.sim demos --skill put_into_bin -n 61 --workers 2 --out $(DATA)/demos/put_into_bin
	$(PY) -m cbfocus.sim demos --skill take_out_of_bin -n 24 --workers 2 --out $(DATA)/demos/take_out_of_bin
	$(PY) -m cbfocus.sim convert $(DATA)/demos/put_into_bin --skill put_into_bin --out $(DATA)/cube_in_out.zarr --workers 2
	$(PY) -m cbfocus.sim convert $(DATA)/demos/take_out_of_bin --skill take_out_of_bin --out $(DATA)/cube_in_out.zarr --workers 2
	$(PY) bench/denoiser_choice.py --store $(DATA)/cube_in_out.zarr --work $(DATA)/denoiser_runs --encoder-steps 1200 --steps 1500
