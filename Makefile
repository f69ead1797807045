# The two commands of the README. Each does all its own set-up on a fresh machine.
SHELL := /bin/bash
ENV := source scripts/env.sh
PYTEST_ARGS ?=

.PHONY: all setup demo test experiments study bench lint docs clean fuzz

all: test

setup:
	@bash scripts/setup.sh

demo: setup
	@$(ENV) && export ROS_DOMAIN_ID=$${ROS_DOMAIN_ID_DEMO:-61} && python scripts/demo.py

test: setup
	@$(ENV) && python -m pytest $(PYTEST_ARGS)

experiments: setup
	@$(ENV) && export ROS_DOMAIN_ID=62 && python -m bitnaza_posture.system.experiments --out results
	@$(MAKE) --no-print-directory study

# The study of issue 10 (every sweep and seed on the fast path, all cores; results/study/).
# STUDY_ARGS=--quick for a few points; STUDY_REALTIME_SEEDS=2 adds Tests 4-9 in real time.
study: setup
	@$(ENV) && export ROS_DOMAIN_ID=$${STUDY_DOMAIN_ID:-62} && python -m bitnaza_posture.system.study \
		--out results/study --realtime-seeds $${STUDY_REALTIME_SEEDS:-0} $(STUDY_ARGS)

# Every benchmarks/bench_*.py; bench_wire_latency (issue 11, docs/latency.md) takes
# BENCH_WIRE_S seconds per case (default 20, four cases).
bench: setup
	@$(ENV) && for b in benchmarks/bench_*.py; do echo "== $$b"; python $$b || exit 1; done

fuzz: setup
	@$(ENV) && export ROS_DOMAIN_ID=68 && python scripts/fuzz.py

lint: setup
	@$(ENV) && python -m pytest test/test_lint.py

docs: setup
	@$(ENV) && python -m bitnaza_msgs_py.gen_docs --write docs/interfaces.md

clean:
	rm -rf build install log .venv results

# Soak (issue 7): the mock robot's graph for SOAK_S seconds per mode (bringup in one process,
# then one process per node); RSS, late cycles, latency and stops per process.
.PHONY: soak load
soak: setup
	@$(ENV) && python scripts/soak.py --duration-s $${SOAK_S:-1800} --domain $${SOAK_DOMAIN_ID:-68}

# Load (issue 7): 60 s at 250 Hz with every core kept busy; overruns and stops, sim and wall clock.
load: setup
	@$(ENV) && python scripts/load_run.py --domain $${LOAD_DOMAIN_ID:-69}
