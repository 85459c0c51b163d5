# v2x_ahd_ros: set-up, tests, demo.  Quick start:  make demo   |   make test
SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV ?= .venv
PY := $(VENV)/bin/python
# Written after a complete set-up; make venv is a no-op while it is newer than every input.
STAMP := $(VENV)/.v2x_ahd_ros_setup.stamp
SETUP_INPUTS := requirements.txt constraints.txt setup.py setup.cfg package.xml \
	resource/v2x_ahd_ros scripts/setup_env.sh \
	$(shell find msg_schemas -type f \( -name '*.msg' -o -name '*.txt' -o -name '*.xml' -o -name '*.cmake' \) 2>/dev/null)

# Per-test time limit (s) for make test; the whole suite must stay < 15 min on 2 cores.
PYTEST_TIMEOUT ?= 300
PYTEST_ARGS ?=
# make bags: arguments for v2x-ahd-sim (see bags/README.md).
BAGS_ARGS ?= samples --out bags --force

.PHONY: help venv test demo lint bags clean-venv constraints

help:
	@echo "make venv        create/reuse $(VENV) with exact pins, build msg_schemas/ into it"
	@echo "make test        run the test suite (sets up the venv first)"
	@echo "make demo        run v2x-ahd-demo"
	@echo "make lint        ruff check"
	@echo "make bags        regenerate the sample bags (BAGS_ARGS='...' for v2x-ahd-sim)"
	@echo "make constraints regenerate constraints.txt from $(VENV) after a deliberate upgrade"
	@echo "make clean-venv  delete $(VENV)"

venv: $(STAMP)

$(STAMP): $(SETUP_INPUTS)
	bash scripts/setup_env.sh "$(VENV)"
	@touch "$@"

test: venv
	$(PY) -m pytest -q -p no:cacheprovider --timeout=$(PYTEST_TIMEOUT) $(PYTEST_ARGS) test/

# DEMO_ARGS: extra arguments for v2x-ahd-demo (e.g. --method late, --bag my_bag).
DEMO_ARGS ?=
demo: venv
	$(VENV)/bin/v2x-ahd-demo $(DEMO_ARGS)

lint: venv
	$(VENV)/bin/ruff check .

bags: venv
	$(VENV)/bin/v2x-ahd-sim $(BAGS_ARGS)

constraints: venv
	bash scripts/freeze_constraints.sh "$(VENV)" > constraints.txt.new && mv constraints.txt.new constraints.txt

clean-venv:
	rm -rf "$(VENV)"
