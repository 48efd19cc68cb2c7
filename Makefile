# Two commands for a new user: `make run` (a short local training) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup run test test-compose lint mdp bench soak soak-short clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip >/dev/null
	# The CPU build first: a plain torch requirement would pull a CUDA build of several GB.
	$(BIN)/pip install torch==2.13.0
	$(BIN)/pip install -e '.[test]'
	touch $(STAMP)

run: setup
	# A short local training (two-core test profile): h-DQN solves MiniGrid's DoorKey-5x5 in
	# under two minutes at the cadence, then plays it greedily. Montezuma: drop --domain minigrid.
	$(BIN)/hdqn train --profile test --domain minigrid --run doorkey --steps 30000 --duration 300
	$(BIN)/hdqn eval runs/doorkey --episodes 20 --epsilon 0

test: setup
	$(BIN)/ruff check .
	# Two workers: most tests wait on processes and sockets, so two share the two cores well.
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

test-compose: setup
	# docker-compose.yml built and run for real (docs/compose.md): as root it installs and
	# starts the engine if none answers, builds the images, runs a stack and removes it.
	# TEST_COMPOSE_ARGS=--cold: both images rebuilt from nothing.
	$(BIN)/python -m scripts.compose_run $(TEST_COMPOSE_ARGS)

soak: setup
	# A run under a fault schedule drawn from --seed, its invariants checked, one table printed
	# (docs/operations.md, Soak); e.g. SOAK_ARGS="--domain montezuma --minutes 120 --seed 7".
	# Then two hosts in network namespaces with a partition between them (bench/two_hosts.py),
	# skipped with its reason where namespaces cannot be made (its exit code 3).
	$(BIN)/python -m bench.soak $(SOAK_ARGS)
	$(BIN)/python -m bench.two_hosts; status=$$?; \
		if [ $$status -eq 3 ]; then echo "two hosts: skipped (the reason is above)"; \
		else exit $$status; fi

soak-short: setup
	# CI's soak: three minutes of MiniGrid under six faults, every kind the soak promises
	# (router restart, truncated checkpoint and snapshot, attach, detach) and one kill, every
	# invariant checked; RSS is judged only in longer runs (a process must live 90 s past warm-up).
	$(BIN)/python -m bench.soak --domain minigrid --minutes 3 --warmup 40 --fault-every 20 \
		--seed 1 --out runs/soak-short

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

mdp: setup
	$(BIN)/hdqn mdp

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
