# Two commands for a newcomer: `make demo` and `make test`. Every target sets itself up
# through scripts/bootstrap.sh (idempotent) and runs inside scripts/env.sh.
SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
ENV := source scripts/env.sh
PYTEST_ARGS ?=
FAULT ?= motor
SPEED ?= 1
BAG ?=
# Unique domain per invocation unless the caller chose one (DDS stays on loopback).
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( 20 + $$$$ % 60 )))

.PHONY: setup build test unit lint colcon-test demo replay bench bench-detect dataset clean
setup build:
	bash scripts/bootstrap.sh

test: build
	$(ENV) && python -m pytest test $(PYTEST_ARGS)

unit: build
	$(ENV) && python -m pytest test/unit $(PYTEST_ARGS)

lint: build
	$(ENV) && ruff check .

# The packages' tests as a ROS 2 workspace runs them (setup.cfg testpaths of each package),
# one package after the other (they share the DDS domain); COLCON_TEST_ARGS e.g.
# --packages-select str_driver or --pytest-args -m "not integration".
COLCON_TEST_ARGS ?=
colcon-test: build
	rm -rf build/test_results
	$(ENV) && colcon test --build-base build --install-base install \
	  --test-result-base build/test_results --executor sequential \
	  --event-handlers console_direct- $(COLCON_TEST_ARGS) \
	  && colcon test-result --test-result-base build/test_results --all

demo: build
	$(ENV) && bash scripts/demo.sh "$(FAULT)" "$(SPEED)"

replay: build
	@test -n "$(BAG)" || { echo "usage: make replay BAG=bags/motor_trial1 [SPEED=1]"; exit 2; }
	$(ENV) && bash scripts/replay.sh "$(BAG)" "$(SPEED)"

# Every bench records its headline figures in docs/bench/results.json (bench/results.py);
# the tables of docs/bench/results.md are generated from it, also when a bench failed.
bench: build
	$(ENV) && failed=""; for b in bench/bench_*.py; do echo "== $$b"; \
	  python "$$b" || failed="$$failed $$b"; done; \
	  python scripts/bench_tables.py; \
	  if [ -n "$$failed" ]; then echo "make bench: failed:$$failed" >&2; exit 1; fi

bench-detect: build
	$(ENV) && python bench/bench_detect.py

dataset: build
	$(ENV) && python scripts/make_dataset.py bags

clean:
	rm -rf build install log
