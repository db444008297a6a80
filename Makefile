# Two commands on a fresh machine: `make demo` and `make test`. Both set themselves up first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo demo-cases test lint colcon-check reproduce clean

setup: $(STAMP)

# Recreated only when the pinned requirements or the package description change.
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -m ssarm_graph.precompile
	touch $(STAMP)

demo: setup
	$(PY) -m ssarm_graph.wiping_demo

# The paper's disturbance cases A-D (config/case_*.yaml), F/T sensor and estimated force in the
# loop: a table and one PNG per run in results/wiping_demo/ (a few minutes). --calibrate: the
# estimator is first calibrated on a free-motion run of each case's arm (as ssarm_calibrate does).
demo-cases: setup
	$(PY) -m ssarm_graph.wiping_demo --cases --calibrate

test: setup lint
	$(PY) -m pytest -q

lint: setup
	$(VENV)/bin/ruff check .

# Regenerates docs/results.md and docs/figures/ (Table 2 and Figs. 5-11, a few minutes).
reproduce: setup
	$(PY) benchmarks/reproduce_paper.py

# What a user with a full ROS 2 install does: colcon build, executables under lib/<package>.
colcon-check: setup
	PATH=$(abspath $(VENV))/bin:$$PATH bash .ci/colcon_check.sh

clean:
	rm -rf $(VENV) build install log *.egg-info
