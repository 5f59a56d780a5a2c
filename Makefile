# abshape — every target creates the virtual environment it needs.
# Override the torch requirement, e.g.:  make test TORCH=torch==2.14.1
PYTHON ?= python3
TORCH ?= torch==2.13.0
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# EXECUTOR=ray: the results targets run on a Ray cluster (RAY_ADDRESS=host:port, else a Ray instance on
# this machine), JOBS tasks at once, e.g. make reproduce EXECUTOR=ray RAY_ADDRESS=head:6379 JOBS=64
EXECUTOR ?= local
RAY_ADDRESS ?=
RUN_ON := --executor $(EXECUTOR)$(if $(RAY_ADDRESS), --ray-address $(RAY_ADDRESS))
# RAY=1: also install Ray (the optional extra abshape[ray]) for --executor ray, e.g. make install RAY=1
RAY ?= $(filter ray,$(EXECUTOR))
RAY_STAMP := $(if $(RAY),$(VENV)/.ray-installed)
STORE ?= abshape-runs
JOBS ?= 2
SEEDS ?= 0-9

.PHONY: help install test test-slow demo benchmarks benchmarks-smoke reproduce results-mountaincar results-ch4 results-upsa-auto results-ch4-fidelity results-ch3 results-ch5 results-new-tasks results-automatic upsa-readings clean

help:  ## list the targets
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-20s %s\n", $$1, $$2}'

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

$(VENV)/.ray-installed: $(STAMP)
	$(BIN)/pip install --quiet -e ".[test,ray]"
	touch $@

install: $(STAMP) $(RAY_STAMP)  ## create .venv and install abshape (torch pinned; override with TORCH=...; RAY=1 adds Ray)

test: $(STAMP) $(RAY_STAMP)  ## lint (ruff), type-check (mypy), then run the fast test suite (slow tests excluded)
	$(BIN)/ruff check abshape_cli registry tests benchmarks
	$(BIN)/mypy abshape_cli registry
	$(BIN)/python -m pytest -q abshape_cli registry tests

test-slow: $(STAMP) $(RAY_STAMP)  ## run only the slow tests (RAY=1: with the Ray executor's)
	$(BIN)/python -m pytest -q -m slow tests

demo: $(STAMP)  ## UPSA vs DQN on MountainCar-v0, 10 seeds at the thesis's budget (Table 4.1), then the figure and the statistics table
	$(BIN)/abshape sweep --store $(STORE) --method dqn,upsa --env MountainCar-v0 --seeds 0-9 --jobs $(JOBS)
	$(BIN)/abshape plot --store $(STORE) --env MountainCar-v0 --method dqn --method upsa --stats --threshold -150 \
		--out $(STORE)/figures/demo-mountaincar

benchmarks: $(STAMP)  ## speed benchmarks (installs stable-baselines3 for the DQN comparison)
	$(BIN)/pip install --quiet -e ".[test,benchmark]"
	$(BIN)/python benchmarks/speed/value_iteration_speed.py
	$(BIN)/python benchmarks/speed/exploration_speed.py
	$(BIN)/python benchmarks/speed/env_speed.py
	$(BIN)/python benchmarks/speed/shaping_speed.py
	$(BIN)/python benchmarks/speed/dqn_speed.py
	$(BIN)/python benchmarks/speed/batched_dqn_speed.py
	$(BIN)/python benchmarks/speed/qlambda_speed.py --long
	$(BIN)/python benchmarks/speed/car_racing_speed.py
	$(BIN)/python benchmarks/speed/lpsa_speed.py
	$(BIN)/python benchmarks/speed/world_models_speed.py
	$(BIN)/python benchmarks/speed/cli_speed.py

benchmarks-smoke: $(STAMP)  ## every benchmark and results script in its quick mode (temporary stores; CI runs it)
	$(BIN)/python benchmarks/speed/value_iteration_speed.py --quick
	$(BIN)/python benchmarks/speed/exploration_speed.py --quick
	$(BIN)/python benchmarks/speed/env_speed.py --quick
	$(BIN)/python benchmarks/speed/shaping_speed.py --quick
	$(BIN)/python benchmarks/speed/dqn_speed.py --quick
	$(BIN)/python benchmarks/speed/batched_dqn_speed.py --quick
	$(BIN)/python benchmarks/speed/qlambda_speed.py --quick
	$(BIN)/python benchmarks/speed/car_racing_speed.py --quick
	$(BIN)/python benchmarks/speed/lpsa_speed.py --quick
	$(BIN)/python benchmarks/speed/world_models_speed.py --quick
	$(BIN)/python benchmarks/speed/checkpoint_cost.py --quick
	$(BIN)/python benchmarks/speed/sweep_batching.py --quick
	$(BIN)/python benchmarks/speed/store_cost.py --quick
	$(BIN)/python benchmarks/speed/cli_speed.py --quick
	$(BIN)/python benchmarks/results/chapter3_results.py --quick
	$(BIN)/python benchmarks/results/figure_3_4.py --quick
	$(BIN)/python benchmarks/results/chapter4_results.py --quick
	$(BIN)/python benchmarks/results/upsa_readings.py --quick
	$(BIN)/python benchmarks/results/upsa_auto_results.py --quick
	$(BIN)/python benchmarks/results/dqn_search.py --quick
	$(BIN)/python benchmarks/results/coverage_stop.py --quick
	$(BIN)/python benchmarks/results/catcher_shaping_scale.py --quick
	$(BIN)/python benchmarks/results/greedy_policies.py --quick
	$(BIN)/python benchmarks/results/chapter5_results.py --quick
	$(BIN)/python benchmarks/results/new_tasks_results.py --quick
	$(BIN)/python benchmarks/results/interval_coverage.py --quick
	$(BIN)/python benchmarks/results/potential_diagnostics.py --quick
	$(BIN)/python benchmarks/results/automatic_results.py --quick

reproduce: results-mountaincar results-ch4 results-upsa-auto results-ch4-fidelity upsa-readings results-ch3 results-ch5 results-new-tasks results-automatic  ## every result figure and table in docs/ (about 16 h on 2 cores, 11 h of it results-automatic; SEEDS=0-2 for a quick look)

results-mountaincar: $(STAMP) $(RAY_STAMP)  ## DQN, MRL and UPSA on MountainCar-v0, Table 4.1 budget (4 min for 10 seeds on 2 cores)
	$(BIN)/python benchmarks/results/chapter4_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--envs MountainCar-v0 --figure docs/figures/mountaincar --json docs/results/mountaincar.json

results-ch4: $(STAMP) $(RAY_STAMP)  ## Figure 4.4: the three domains, Table 4.1 budgets, our first DQN defaults (2x64, replay 50 000) everywhere (35 min for 10 seeds on 2 cores; SEEDS=0-2 for a look)
	$(BIN)/python benchmarks/results/chapter4_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--extra abshape/Catcher-v0:omega-0.1 --set dqn.hidden=64,64 --set dqn.buffer_size=50000

results-ch4-fidelity: $(STAMP) $(RAY_STAMP)  ## the fidelity checks of docs/results-ch4.md: Puddle World's DQN search (design seeds 100-104), the methods at its choice (the preset), Catcher's 2 500-state reading and omega = 1 with unseen = nearest (1 h 36 min alone on 2 cores, about 1 h 20 min after results-upsa-auto)
	$(BIN)/python benchmarks/results/dqn_search.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --env abshape/PuddleWorld-v0 --seeds 100-104
	$(BIN)/python benchmarks/results/chapter4_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--envs abshape/PuddleWorld-v0 --extra abshape/PuddleWorld-v0:auto-nearest \
		--figure docs/figures/figure-4-4-puddleworld-searched --json docs/results/chapter4-puddleworld-searched.json
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants preset \
		--envs abshape/PuddleWorld-v0 --json docs/results/upsa-preset-puddleworld.json
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants halved \
		--envs abshape/Catcher-v0 --json docs/results/catcher-2500.json
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants unseen-nearest \
		--envs abshape/Catcher-v0 --json docs/results/catcher-omega1-nearest.json

results-upsa-auto: $(STAMP) $(RAY_STAMP)  ## UPSA without a hand-found ω (scale auto + unseen nearest) against DQN, 10 seeds (42 min on 2 cores); its design diagnostics on seeds 100-104
	$(BIN)/python benchmarks/results/coverage_stop.py --seeds 100-104
	$(BIN)/python benchmarks/results/catcher_shaping_scale.py --seeds 100-104
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants auto-nearest \
		--envs MountainCar-v0 --json docs/results/upsa-auto-mountaincar.json
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants auto-nearest \
		--envs abshape/PuddleWorld-v0 --json docs/results/upsa-auto-puddleworld.json
	$(BIN)/python benchmarks/results/upsa_auto_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) --variants auto-nearest \
		--envs abshape/Catcher-v0 --json docs/results/upsa-auto-catcher.json

results-ch3: $(STAMP) $(RAY_STAMP)  ## Chapter 3: Q(lambda) with tilings and rooms on five maps (10 seeds) and Big (3), Figs 3.1-3.4 (1.5 h on 2 cores)
	$(BIN)/python benchmarks/results/chapter3_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--maps Standard,Open,Strips,HighConnectivity,LowConnectivity
	$(BIN)/python benchmarks/results/chapter3_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds 0-2 --maps Big --omegas 1 \
		--json docs/results/chapter3-big.json --figures docs/figures/big
	$(BIN)/python benchmarks/results/figure_3_4.py --store $(STORE)

results-ch5: $(STAMP) $(RAY_STAMP)  ## Chapter 5, small profile: rollouts, VAE, abstract agent, DQN, LPSA, World Models on CarRacing, 3 seeds (47 min on 2 cores)
	$(BIN)/python benchmarks/results/chapter5_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --profile small --seeds 0-2

results-new-tasks: $(STAMP) $(RAY_STAMP)  ## UPSA vs DQN on Acrobot-v1 and CartPole-v1, tasks the thesis never used, 5 seeds (3 min on 2 cores)
	$(BIN)/python benchmarks/results/new_tasks_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds 0-4

UNCAPPED = --set shaping.loudness=0
# the passes made before the cap on the potential's loudness was an automatic rule (it changes CartPole's and
# two Mountain Car seeds' potentials, no other task's on seeds 0-9)
NOT_COUNTED = --set dqn.replay_exploration=false --set dqn.exploration_in_budget=false
# the automatic rules before the exploration became the learner's start: the runs of docs/results/automatic.json,
# which the other passes are compared with

results-automatic: $(STAMP) $(RAY_STAMP)  ## UPSA with nothing hand-set (--preset auto) against the unshaped learner on six tasks, 10 seeds: abshape's DQN before the exploration was the learner's start, then with the interpolated potential, with termination as an abstract action (amdp.termination=end-state), with the learner replaying the exploration (dqn.replay_exploration) and with the exploration counted in the learner's budget (dqn.exploration_in_budget), without and with the replay, and with terminal states only where most entries ended (amdp.terminal_share); SB3's DQN (rl-baselines3-zoo's values where the zoo has the task) on all six tasks; both with the cap on the potential's loudness (the current rules) where it changes a potential, CartPole and Mountain Car; and abshape's DQN with unseen abstract states at the best value (solve.unseen=best) (about 11 h on 2 cores)
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(NOT_COUNTED) $(UNCAPPED)
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(NOT_COUNTED) $(UNCAPPED) --set shaping.interpolate=true --versus docs/results/automatic.json \
		--json docs/results/automatic-interpolated.json --figures docs/figures/automatic-interpolated
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(NOT_COUNTED) $(UNCAPPED) --set amdp.termination=end-state --versus docs/results/automatic.json \
		--json docs/results/automatic-end-state.json --figures docs/figures/automatic-end-state
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(UNCAPPED) --set dqn.replay_exploration=true --set dqn.exploration_in_budget=false \
		--versus docs/results/automatic.json \
		--json docs/results/automatic-replay.json --figures docs/figures/automatic-replay
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(UNCAPPED) --set dqn.exploration_in_budget=true --set dqn.replay_exploration=false \
		--versus docs/results/automatic.json \
		--json docs/results/automatic-budget.json --figures docs/figures/automatic-budget
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(UNCAPPED) --set dqn.exploration_in_budget=true --set dqn.replay_exploration=true \
		--versus docs/results/automatic.json \
		--json docs/results/automatic-budget-replay.json --figures docs/figures/automatic-budget-replay
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn $(UNCAPPED) --tasks abshape/Catcher-v0,Acrobot-v1,LunarLander-v3,CartPole-v1 --set amdp.terminal_share=0.5 \
		--versus docs/results/automatic-budget-replay.json \
		--json docs/results/automatic-terminal-share.json --figures docs/figures/automatic-terminal-share
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners sb3 $(UNCAPPED) --tasks MountainCar-v0,Acrobot-v1,CartPole-v1,LunarLander-v3 \
		--json docs/results/automatic-sb3-budget-replay.json --figures docs/figures/automatic-sb3-budget-replay
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners sb3 $(UNCAPPED) --tasks abshape/PuddleWorld-v0,abshape/Catcher-v0 \
		--json docs/results/automatic-sb3-budget-replay-pw-catcher.json \
		--figures docs/figures/automatic-sb3-budget-replay-pw-catcher
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn --tasks CartPole-v1,MountainCar-v0 --no-goal --versus docs/results/automatic-budget-replay.json \
		--json docs/results/automatic-loudness.json --figures docs/figures/automatic-loudness
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners sb3 --tasks CartPole-v1 --versus docs/results/automatic-sb3-budget-replay.json \
		--json docs/results/automatic-sb3-loudness.json --figures docs/figures/automatic-sb3-loudness
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn --no-goal --set solve.unseen=best --versus docs/results/automatic-budget-replay.json \
		--json docs/results/automatic-unseen-best.json --figures docs/figures/automatic-unseen-best
	$(BIN)/python benchmarks/results/automatic_results.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds $(SEEDS) \
		--learners dqn --tasks CartPole-v1,MountainCar-v0 --no-goal --set solve.unseen=best \
		--versus docs/results/automatic-loudness.json \
		--json docs/results/automatic-unseen-best-cap.json --figures docs/figures/automatic-unseen-best-cap

upsa-readings: $(STAMP) $(RAY_STAMP)  ## the open readings (docs/readings.md) on MountainCar-v0, 5 seeds (6 min on 2 cores)
	$(BIN)/python benchmarks/results/upsa_readings.py --store $(STORE) $(RUN_ON) --jobs $(JOBS) --seeds 0-4

clean:  ## remove the virtual environment (the run store is kept)
	rm -rf $(VENV)
