# Two commands do all the set-up: `make demo` and `make test`.
# The virtual environment is rebuilt only when a pinned requirement changes.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
REQS := requirements/base.txt requirements/ros.txt requirements/dev.txt
STAMP := $(VENV)/.pins-$(shell cat $(REQS) setup.py | sha1sum | cut -c1-12)

.PHONY: venv test lint demo model bench clean

venv: $(STAMP)

$(STAMP): $(REQS) setup.py
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet $(foreach r,$(REQS),-r $(r))
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

lint: venv
	$(BIN)/ruff check pdpp_ros test benchmarks launch setup.py
	$(BIN)/ruff format --check pdpp_ros test benchmarks launch setup.py

test: lint
	$(BIN)/python -m pytest -q test

demo: venv
	$(BIN)/python -m pdpp_ros.demo

model: venv
	$(BIN)/python -m pdpp_ros.train.make_model

bench: venv
	for b in benchmarks/*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build install log *.egg-info
