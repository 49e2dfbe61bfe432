# Two entry points for a fresh machine: `make run` (the main job) and `make test`.
# Each creates the virtual environment it needs in .venv on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results

export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export NUMBA_NUM_THREADS ?= 1

.PHONY: run reproduce test test-faults test-routes test-rllib docs lint format bench tune train stress fuzz clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned: 2.13.0 is the CPU build this machine has on disk (an unpinned torch,
	# pulled in by stable-baselines3, would be a multi-GB CUDA build)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test,bench,sb3]'
	touch $@

run: $(BIN)/.installed
	$(BIN)/auv-marl reproduce --quick -o $(OUT)/quick

reproduce: $(BIN)/.installed
	$(BIN)/auv-marl reproduce -o $(OUT)/full

tune: $(BIN)/.installed
	$(BIN)/auv-marl tune --budget 32 -j 2 --ship

test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q -n 2 -m "not routes and not faults and not stress"

# kill-and-resume trials of the tuning and the training (tests marked `faults`), after the suite
test-faults: $(BIN)/.installed
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m faults

# the heavy third-party routes (tests marked `routes`: Ray sweeps, TorchRL, the API reference,
# the report in headless Chromium), after the suite: their extras installed here, one xdist group
# per shared cluster. RLlib's tests skip here (ray[rllib] pins another gymnasium: test-rllib).
$(BIN)/.routes: $(BIN)/.installed pyproject.toml
	$(BIN)/pip install --quiet -e '.[test,bench,sb3,ray,torchrl,docs,browser]'
	touch $@

test-routes: $(BIN)/.routes
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup -m routes

# RLlib's route in its own virtual environment, since ray[rllib] 2.61 pins gymnasium 1.2.2 while
# .venv runs 1.4; the Gymnasium and PettingZoo conformance tests run again there on 1.2.2
RLLIB_VENV ?= .venv-rllib
$(RLLIB_VENV)/bin/.installed: pyproject.toml
	$(PYTHON) -m venv $(RLLIB_VENV)
	$(RLLIB_VENV)/bin/pip install --quiet --upgrade pip
	$(RLLIB_VENV)/bin/pip install --quiet torch==2.13.0
	$(RLLIB_VENV)/bin/pip install --quiet -e '.[test,sb3,rllib]'
	touch $@

test-rllib: $(RLLIB_VENV)/bin/.installed
	$(RLLIB_VENV)/bin/python -m pytest -q -n 2 --dist loadgroup tests/test_rllib.py \
		tests/test_ecosystem.py tests/test_env.py tests/test_dead_agents.py tests/test_vector.py

# the API reference from the docstrings, warnings as errors -> docs/api/_build/index.html
docs: $(BIN)/.routes
	$(BIN)/python -m sphinx -W --keep-going -q -b html docs/api docs/api/_build

format: $(BIN)/.installed
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

# the sweep's whole kill-and-rerun matrix (the suite runs a subset covering every pair), then
# randomised trials (not in CI): TRIALS=40 SEED=0
stress: $(BIN)/.installed
	$(BIN)/python -m pytest -q -n 2 -m stress
	$(BIN)/python -m tests.stress_sweep --trials $(or $(TRIALS),40) --seed $(or $(SEED),0)

# randomised scenario files (not in the suite; tests/test_bad_input.py runs 30 of its cases): each
# must be a ScenarioError or a scenario that resets and steps, each within 5 s. CASES=500 SEED=0
fuzz: $(BIN)/.installed
	$(BIN)/python -m tests.fuzz_scenarios --cases $(or $(CASES),500) --seed $(or $(SEED),0)

bench: $(BIN)/.installed
	$(BIN)/auv-marl bench all

clean:
	rm -rf $(VENV) $(RLLIB_VENV) $(OUT) docs/api/_build

# the learned methods: resumable jobs, two at a time (rerun to continue after an interruption),
# each shipped to policies/trained/ when done; then rl_trigger at two more trigger prices (its own
# small front); fails if any fails
RL_PPO_STEPS ?= 3000000
RL_TRIGGER_STEPS ?= 1200000
RL_PRICE_STEPS ?= 600000
train: $(BIN)/.installed
	$(BIN)/auv-marl train -m rl_ppo --timesteps $(RL_PPO_STEPS) --seed 0 -o $(OUT)/train/rl_ppo --resume --ship -q & p1=$$!; \
	$(BIN)/auv-marl train -m rl_trigger --timesteps $(RL_TRIGGER_STEPS) --seed 0 -o $(OUT)/train/rl_trigger --resume --ship -q & p2=$$!; \
	wait $$p1 && wait $$p2
	$(BIN)/auv-marl train -m rl_trigger --trigger-price 0.003 --timesteps $(RL_PRICE_STEPS) --seed 0 -o $(OUT)/train/rl_trigger@trigger0.003 --resume --ship -q & p1=$$!; \
	$(BIN)/auv-marl train -m rl_trigger --trigger-price 0.03 --timesteps $(RL_PRICE_STEPS) --seed 0 -o $(OUT)/train/rl_trigger@trigger0.03 --resume --ship -q & p2=$$!; \
	wait $$p1 && wait $$p2
