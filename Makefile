# The two commands of the README: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/covis demo

# The suite in two runs that together select every test (each fails on its own if it collects
# none): the unit tests on both cores (pytest-xdist), then the multi-process end-to-end and
# network tests one at a time, since they time real processes and share the machine's ports.
test: $(STAMP)
	$(VENV)/bin/ruff check agent protocol sim_world launch_scripts tests
	$(VENV)/bin/python -m pytest -q -n 2 -m "not slow and not network" --durations=10
	$(VENV)/bin/python -m pytest -q -m "slow or network" --durations=20

lint: $(STAMP)
	$(VENV)/bin/ruff check agent protocol sim_world launch_scripts tests

clean:
	rm -rf $(VENV) build *.egg-info
