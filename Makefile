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

test: $(STAMP)
	$(VENV)/bin/ruff check agent protocol sim_world launch_scripts tests
	$(VENV)/bin/python -m pytest -q --durations=25

lint: $(STAMP)
	$(VENV)/bin/ruff check agent protocol sim_world launch_scripts tests

clean:
	rm -rf $(VENV) build *.egg-info
