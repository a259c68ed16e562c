# pbc_formation: developer and CI entry points.
#   make venv    create/refresh .venv (Python 3.11) with the pinned deps and an editable install
#   make demo    the thesis scenario through the ROS 2 nodes, bag in out/demo_bag, plots in out/plots
#   make test    the test suite, on a per-run ROS domain, loopback discovery only
#   make bench   every benchmarks/bench_*.py
#   make mutate  mutation check of the core (tools/mutate.py; long, not part of make test)
#   make results the experiment and simulation tables of docs/results.md (tools/results.py)
#   make lint    flake8, if installed in .venv
#   make lock    regenerate requirements-lock.txt from a fresh venv
#   make clean   build products (make distclean also removes .venv)

SHELL := /bin/bash
.DEFAULT_GOAL := venv

PYTHON ?= $(shell command -v python3.11 >/dev/null 2>&1 && echo python3.11 || echo python3)
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.stamp
PIP_FLAGS := -q --disable-pip-version-check
PYTEST_ARGS ?=
TEST_WORKERS ?= 2
LOCK_VENV := build/lock-venv

# The domain is the user's ROS_DOMAIN_ID, else 1..100 from the PID. DDS stays on this host:
# `pbc-formation run` applies the host-only policy (pbc_formation/nodes/dds.py) unless the
# user opted in; the test session (test/conftest.py) applies it whatever the user set.
ROS_ENV = ROS_DOMAIN_ID="$${ROS_DOMAIN_ID:-$$(( $$$$ % 100 + 1 ))}" \
	RMW_IMPLEMENTATION=rmw_fastrtps_cpp

.PHONY: venv demo test bench mutate results lint lock clean distclean

venv: $(STAMP)

# Re-run only when the dependency declarations or the C plant kernel change (the editable
# install builds pbc_formation/core/_plant*.so in place); a second `make venv` is a no-op.
$(STAMP): requirements.txt requirements-lock.txt setup.py setup.cfg pbc_formation/core/_plant.c
	@test -x $(VPY) || { echo "creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	@$(VPY) -c 'import sys; sys.version_info[:2] == (3, 11) or print("warning: $(VENV) is Python %d.%d; the pins are for 3.11" % sys.version_info[:2])'
	$(VPY) -m pip install $(PIP_FLAGS) --upgrade pip -c requirements-lock.txt
	$(VPY) -m pip install $(PIP_FLAGS) -r requirements.txt -c requirements-lock.txt
	$(VPY) -m pip install $(PIP_FLAGS) --no-deps -e .
	@touch $@

# The default scenario through the ROS 2 nodes (simulator, controller, four drivers, recorder
# in one process, lock-step sim time): thesis simulation, APBVC, U = 0.8. Records a bag,
# prints the summary, then analyses the bag and writes the thesis-style plots.
demo: venv
	@rm -rf out/demo_bag && mkdir -p out
	$(ROS_ENV) $(VENV)/bin/pbc-formation run --config config/thesis_sim.yaml --scheme apbvc \
		--uncertainty 0.8 --record out/demo_bag
	$(VENV)/bin/pbc-formation analyze out/demo_bag --plots out/plots
	@echo "bag: out/demo_bag  plots: out/plots/"

# ROS_DOMAIN_ID: the user's if set, else 1..100 from this shell's PID, so that concurrent
# runs on one machine do not discover each other's nodes. Two pytest-xdist workers (one per
# core; TEST_WORKERS=1 for one), a test file per worker, each on its own domain (conftest).
# PYTEST_ARGS: e.g. "test/test_sweep.py -x" runs that file only (pytest.ini: testpaths = test).
test: venv
	$(ROS_ENV) $(VPY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15 $(PYTEST_ARGS)

bench: venv
	@if [ -d benchmarks ]; then $(VPY) -m benchmarks; else echo 'no benchmarks'; fi

# Each mutation of tools/mutate.py on a temporary copy of the package; every one must make
# the core tests fail (about 1-2 minutes per mutation on 2 cores).
mutate: venv
	$(VPY) tools/mutate.py $(MUTATE_ARGS)

# The comparison tables with the thesis (docs/results.md), printed as markdown.
results: venv
	$(VPY) tools/results.py $(RESULTS_ARGS)

lint: venv
	@if [ -x $(VENV)/bin/flake8 ]; then \
		$(VENV)/bin/flake8 setup.py pbc_formation test benchmarks; \
	else \
		echo "flake8 is not installed in $(VENV) (lint is optional: $(VPY) -m pip install flake8)"; \
	fi

# Pins every package that `pip install -r requirements.txt` resolves to, pip and setuptools
# included; the project itself is left out.
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install $(PIP_FLAGS) --upgrade pip
	$(LOCK_VENV)/bin/python -m pip install $(PIP_FLAGS) -r requirements.txt
	{ echo '# Full `pip freeze --all` of a fresh Python 3.11 venv after'; \
	  echo '#   pip install -r requirements.txt   (regenerate with `make lock`)'; \
	  $(LOCK_VENV)/bin/python -m pip freeze --all --exclude pbc_formation; } > requirements-lock.txt
	rm -rf $(LOCK_VENV)

clean:
	rm -rf out build install log .pytest_cache .hypothesis *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV) pbc_formation/core/_plant*.so
