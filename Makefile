VENV ?= .venv
PY := $(VENV)/bin/python
export OMP_NUM_THREADS ?= 2
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1

.PHONY: venv sim-setup demo demo-synthetic test fuzz faults bench bench-load bench-denoiser bench-train up dataset train release eval

venv:
	scripts/setup.sh $(VENV)

## SAPIEN's CPU Vulkan driver: Mesa lavapipe unpacked into ${CBF_CACHE:-.cache}/vulkan (apt-get, once;
## skipped when VK_ICD_FILENAMES names a driver). Importing cbfocus.sim.tasks only points Vulkan at it;
## demo and up never start the simulator.
sim-setup:
	@if [ -z "$$VK_ICD_FILENAMES" ]; then scripts/setup_vulkan.sh > /dev/null; fi

DATA ?= data
RUN ?= runs/cbf-cpu
CKPT ?= checkpoints/cbf-cpu-13skills
# DDIM steps the released checkpoint is served with (bench/denoiser_choice.py's choice)
DENOISE_STEPS ?= 1
# the `cpu` recipe's length: the shipped policy's 22,000 steps (100-121 min on two cores with bf16)
STEPS ?= 22000
# STOP_AT=N stops (and saves) at step N of the STEPS schedule; the same command without it resumes
SEEDS ?= 50
DEMO_SEEDS ?= 3
DEMO_SCENE ?= CBF-CubeOutAndIn-v1
# one process serves every stage (embedded planner), the sim client's episodes run beside it
STACK_ENV = CBF_CHECKPOINT=$(CKPT) CBF_PLANNER_MODE=embedded CBF_TORCH_THREADS=1
# the shipped policy's action space: offsets from the current joints, but absolute joint targets for the
# four skills that lost with offsets (docs/experiments.md, "A per-skill action space")
ABSOLUTE_SKILLS ?= pull_around_obstacle_left,pull_around_obstacle_right,pull_cube_with_tool,push_past_obstacle
TRAIN_CMD = $(PY) -m cbfocus.training --store $(DATA)/skills.zarr --out $(RUN) --preset cpu --steps $(STEPS) --batch-size 64 \
  --action-space relative --absolute-skills $(ABSOLUTE_SKILLS) $(if $(STOP_AT),--stop-at $(STOP_AT))

## install + main job: the shipped checkpoint behind the whole stack; composition episodes of one family
## driven over HTTP by the simulated robot client; sub-goal outcomes as they happen, an mp4 per episode,
## outputs/demo/results.md
demo: venv sim-setup
	@rm -rf outputs/demo/episodes.jsonl.gz outputs/demo/episodes.jsonl outputs/demo/episodes outputs/demo/videos; mkdir -p outputs/demo
	$(STACK_ENV) $(PY) -m services.launch --log outputs/demo/stack.log -- \
	  $(PY) -m harness.evaluate --scenes $(DEMO_SCENE) --seeds $(DEMO_SEEDS) --workers 1 --video $(DEMO_SEEDS) \
	    --verbose --checkpoint $(CKPT) --out outputs/demo

## the synthetic reach task: focused vs unfocused policies trained and compared (about 4 min)
demo-synthetic: venv
	$(PY) -m cbfocus.demo --out outputs/demo-synthetic

## the training data: 100 expert demonstrations of each of the 13 atomic skills -> $(DATA)/skills.zarr (resumable)
dataset: venv sim-setup
	$(PY) -m cbfocus.sim dataset --out $(DATA)

## data + the `cpu` recipe's training, resumable (both skip what is done)
train: dataset
	$(TRAIN_CMD)

## a run's policy as the checkpoint to ship (float16) with its model card
release: venv
	$(PY) -m cbfocus.training.release $(RUN) --out $(CKPT) --dataset $(DATA)/dataset.json --results results \
	  --denoise-steps $(DENOISE_STEPS)

## the scene-graph table: 13 atomic skills + 6 composition scenes x $(SEEDS) seeds of the test split, over HTTP -> results/
eval: venv sim-setup
	@mkdir -p results
	$(STACK_ENV) $(PY) -m services.launch --log results/stack.log -- \
	  $(PY) -m harness.evaluate --suite table --split test --seeds $(SEEDS) --workers 2 --checkpoint $(CKPT) --out results

## install + tests (Debian's nginx and docker-compose too, where this runs as root: scripts/setup_test_tools.sh)
test: venv sim-setup
	@scripts/setup_test_tools.sh
	$(PY) -m pytest -q

## schema fuzzing of every service of a real stack, JSON and msgpack (tests/fuzzing.py); the last line counts the answers
FUZZ_EXAMPLES ?= 500
fuzz: venv
	$(PY) -m tests.fuzzing --examples $(FUZZ_EXAMPLES)

## the fault tests (processes killed, stopped, restarted), every HTTP call counted; the last line counts them
faults: venv
	$(PY) -m tests.faults

## the whole stack on loopback, in the foreground (Ctrl-C stops it)
up: venv
	$(PY) -m services.launch

bench: venv sim-setup
	$(PY) bench/policy_latency.py
	$(PY) bench/act_latency.py
	$(PY) bench/experts.py
	$(PY) bench/synthetic_steps.py
	$(PY) bench/composition_expert.py
	$(PY) bench/method_cost.py

## 1, 4, 16 and 64 concurrent episodes against the local stack, the defaults against the settings before (about 20 min)
bench-load: venv
	$(PY) bench/load.py --variant "before:CBF_INFERENCE_WORKERS=1,CBF_INFERENCE_QUEUE=8" --variant "batched:CBF_POLICY_BATCH=8" --variant "after:"

bench-train: venv
	$(PY) bench/train_speed.py --store $(DATA)/skills.zarr

## the denoiser study on the data set's CubeOutAndIn family (its two skills' demonstrations) -> candidates
bench-denoiser: dataset
	$(PY) bench/denoiser_choice.py --store $(DATA)/skills.zarr --skills put_into_bin take_out_of_bin \
	  --work $(DATA)/denoiser_runs --encoder-steps 1200 --steps 1500
