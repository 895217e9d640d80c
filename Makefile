# Two commands: `make run` (virtual rig) and `make test`. Both create .venv from pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: run test soak bench clean sim

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# The virtual rig on ptys (run/ahrs, run/servo) plus the daemon with the designed controller.
run: $(STAMP) build/controller.json
	@bash -c 'mkdir -p build; $(VENV)/bin/gspd sim --scenario sim/scenarios/demo.toml --run-dir run > build/sim.log 2>&1 & \
	  SIM=$$!; trap "kill $$SIM 2>/dev/null; wait $$SIM 2>/dev/null" EXIT; \
	  for i in $$(seq 100); do [ -e run/ahrs ] && [ -e run/servo ] && break; sleep 0.1; done; \
	  echo "virtual rig: run/ahrs, run/servo (log: build/sim.log); zenoh on tcp/127.0.0.1:7447"; \
	  OPENBLAS_NUM_THREADS=1 $(VENV)/bin/gspd run --config systemd/gspd-virtual.toml --status-lines $(ARGS)'

build/controller.json: $(STAMP) systemd/gspd-virtual.toml
	mkdir -p build
	$(VENV)/bin/gspd design --config systemd/gspd-virtual.toml --out build/controller.json

test: $(STAMP)
	$(PY) -m pytest -q

sim: $(STAMP)
	$(VENV)/bin/gspd sim --scenario sim/scenarios/demo.toml $(ARGS)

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
