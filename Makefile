# Two commands: `make run` (virtual rig) and `make test`. Both create .venv from pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: run test soak bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/gspd sim --scenario sim/scenarios/demo.toml $(ARGS)

test: $(STAMP)
	$(PY) -m pytest -q

soak: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) bench/bench_decoder.py
	$(PY) bench/bench_lockstep.py
	$(PY) bench/bench_design.py
	mkdir -p build/bench
	$(VENV)/bin/gspd bench tick --workdir build/bench --json build/bench/tick.json
	$(VENV)/bin/gspd bench compare --workdir build/bench --json build/bench/compare.json --plot build/bench/compare.png

clean:
	rm -rf $(VENV) build *.egg-info
