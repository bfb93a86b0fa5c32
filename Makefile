# Two commands: `make demo` and `make test`. Both create .venv (pinned requirements) when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: venv tf2-msgs test demo bags results results-resume benchmarks clean

$(STAMP): requirements.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

venv: $(STAMP)

# /tf needs tf2_msgs, which is not on PyPI: built here from its one-line definition against the
# venv's ROS wheels (cmake and g++, ~25 s once; scripts/build_tf2_msgs.sh). `make test` tries it;
# where it cannot be built the node logs that /tf is off and the /tf test skips, saying why.
TF2_STAMP := $(VENV)/.tf2_msgs-stamp
$(TF2_STAMP): $(STAMP) scripts/build_tf2_msgs.sh
	@if scripts/build_tf2_msgs.sh $(VENV) $(VENV)/tf2_msgs; then touch $(TF2_STAMP); \
	else echo "tf2_msgs was not built (above): no /tf from the node in this venv; the rest works"; fi

tf2-msgs: $(TF2_STAMP)

# Two workers (pytest-xdist; each live test takes its own locked ROS domain): 2 cores, about half the time.
TEST_WORKERS ?= 2
test: venv tf2-msgs
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal test

demo: venv
	$(PY) -m robust_backend.tools.demo --output demo_output

bags: venv
	$(PY) -m robust_backend.tools.make_bags bags

# The committed snapshot: the `quick` protocol from scratch (old results of other code removed),
# then its tables and plots. `make results-resume` continues an interrupted run instead.
# RESULTS_ARGS: e.g. --workers 4, or --scheduler tcp://HOST:8786 for a Dask cluster.
RESULTS := benchmarks/results
results: venv
	rm -rf $(RESULTS)/quick.jsonl $(RESULTS)/quick.poses $(RESULTS)/*.png
	$(MAKE) results-resume

results-resume: venv
	$(PY) -m robust_backend.tools.evaluate --protocol quick --results $(RESULTS)/quick.jsonl --report $(RESULTS) $(RESULTS_ARGS)

clean:
	rm -rf $(VENV) build install log demo_output .pytest_cache
