# Two commands: `make demo` and `make test`. Both create .venv (pinned requirements) when missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: venv test demo bags results benchmarks clean

$(STAMP): requirements.txt setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

venv: $(STAMP)

test: venv
	$(PY) -m pytest -q test

demo: venv
	$(PY) -m robust_backend.tools.demo --output demo_output

bags: venv
	$(PY) -m robust_backend.tools.make_bags bags

results: venv
	$(PY) -m robust_backend.tools.evaluate --protocol quick --results benchmarks/results/quick.jsonl --report benchmarks/results

clean:
	rm -rf $(VENV) build install log demo_output .pytest_cache
