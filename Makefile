# The README's two commands: `make demo` (the main job) and `make test` (the test suite).
# `make demo` runs the reproduction study in its quick mode (`emgps reproduce --quick`).
# Both create .venv if it is missing and install the package with its test extras; pip
# takes the pins in constraints.txt (torch: the CPU build).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
DEMO_OUT ?= results/reproduce-quick

.PHONY: install demo test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): setup.cfg pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/emgps reproduce --quick --out $(DEMO_OUT)

test: install
	$(BIN)/python -m pytest --nbmake tests notebooks

bench: install
	$(BIN)/emgps bench --out results/bench.json
	for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
