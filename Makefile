# Two commands: `make run` (virtual rig) and `make test`. Both create .venv from pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EXTRAS := test,peers,cluster,foxglove
ARGS   ?=

.PHONY: run test test-fast soak bench clean sim lock

# The releases in constraints.txt: the set the suite and the figures in docs/ were measured with
# (pyproject.toml keeps the ranges a plain `pip install` takes).
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[$(EXTRAS)]'
	touch $(STAMP)

# constraints.txt anew: the newest releases pyproject.toml's ranges admit, installed into a scratch
# venv and frozen. Run `make test` on it before committing it.
lock:
	rm -rf build/lock && mkdir -p build && $(PYTHON) -m venv build/lock
	build/lock/bin/python -m pip install --quiet --upgrade pip
	build/lock/bin/python -m pip install --quiet '.[$(EXTRAS)]'
	{ sed -n '/^#/p' constraints.txt; build/lock/bin/python -m pip freeze --exclude gspd; } > build/constraints.txt
	mv build/constraints.txt constraints.txt && rm -rf build/lock

# The virtual rig on ptys (build/run/ahrs, build/run/servo) plus the daemon with the designed
# controller. The rig runs in its own session (setsid): Ctrl-C reaches the daemon alone, which parks
# the servos at the safe pose and exits; only then is the rig stopped.
run: $(STAMP) build/controller.json
	@bash -c 'mkdir -p build; setsid $(VENV)/bin/gspd sim --scenario sim/scenarios/demo.toml --run-dir build/run --duration 0 > build/sim.log 2>&1 & \
	  SIM=$$!; trap "kill $$SIM 2>/dev/null; wait $$SIM 2>/dev/null" EXIT; \
	  for i in $$(seq 100); do [ -e build/run/ahrs ] && [ -e build/run/servo ] && break; sleep 0.1; done; \
	  echo "virtual rig: build/run/ahrs, build/run/servo (log: build/sim.log); zenoh on tcp/127.0.0.1:7447"; \
	  OPENBLAS_NUM_THREADS=1 $(VENV)/bin/gspd run --config sim/virtual.toml --status-lines $(ARGS)'

# Redesigned when the config or the code that sets the defaults, designs or checks the whole loop
# changes (`gspd run` refuses, exit 78, an artifact of another fingerprint or one whose whole-loop
# record is missing or was made with other loop keys).
build/controller.json: $(STAMP) sim/virtual.toml $(wildcard gspd/*.py gspd/design/*.py gspd/control/*.py)
	mkdir -p build
	$(VENV)/bin/gspd design --config sim/virtual.toml --out build/controller.json

# Two streams at once, so the suite takes the longer of them rather than their sum (23 min in one
# stream): the HIL tests (real daemons on the virtual rig in wall time, about half a core each), then
# the CPU-bound modules of HIL_TAIL so the streams end together, beside the rest (CPU-bound) at the
# lowest priority, so the daemons keep their ticks. The HIL stream's report follows the other's
# (and stays in build/test-hil.log); either failing fails the target.
HIL_TAIL := tests/test_identify.py tests/test_paper.py tests/test_sway.py

test: $(STAMP)
	$(PY) -m ruff check .
	@mkdir -p build; \
	  ( $(PY) -m pytest -q -m "hil and not slow" -o cache_dir=build/.pytest_cache_hil; a=$$?; \
	    $(PY) -m pytest -q -m "not hil and not slow" -o cache_dir=build/.pytest_cache_hil $(HIL_TAIL); b=$$?; \
	    [ $$a -eq 0 ] && [ $$b -eq 0 ] ) > build/test-hil.log 2>&1 & hil=$$!; \
	  nice -n 19 $(PY) -m pytest -q -m "not hil and not slow" $(addprefix --ignore=,$(HIL_TAIL)); rest=$$?; \
	  wait $$hil; h=$$?; echo "--- the HIL stream (build/test-hil.log):"; cat build/test-hil.log; \
	  [ $$rest -eq 0 ] && [ $$h -eq 0 ]

# The fast tier: unit and property tests only (no processes, no designs), in seconds.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not hil and not design and not cli"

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
