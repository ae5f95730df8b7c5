# persense: the two set-up commands are `make demo` and `make test`.
#
# Both install exact versions from the locks in requirements/ (made by `make lock`), so that a
# fresh clone today and one in six months run the same code and print the same numbers:
#   requirements/build.txt    pip, setuptools and wheel (from requirements/build.in)
#   requirements/runtime.txt  what persense itself needs: the demo, the daemon, the simulator
#   requirements/test.txt     that and the test extras (MAVProxy, MAVSDK, dask, mypy, ruff, ...)
# `make test-latest` ignores the locks and tests against the newest releases instead.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip --disable-pip-version-check
LOCKS := requirements
# The resolver `make lock` runs (uv's `pip compile --universal`: one lock for every platform).
UV := uv==0.13.15
# Debian packages the tests need, each with the program that shows it is there (chromium:
# the console's browser tests drive it with Playwright, never a browser Playwright downloads).
SYSTEM_PACKAGES := mosquitto=/usr/sbin/mosquitto chromium=/usr/bin/chromium
LATEST := .venv-latest

.PHONY: demo test test-latest check lint typecheck bench campaign system-packages lock clean

$(VENV)/.build: $(LOCKS)/build.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@echo "== $(VENV): pip and the build tools from $(LOCKS)/build.txt"
	$(PIP) install --require-hashes -r $(LOCKS)/build.txt
	@touch $@

$(VENV)/.demo: $(VENV)/.build $(LOCKS)/runtime.txt pyproject.toml
	@echo "== $(VENV): what persense needs, from $(LOCKS)/runtime.txt"
	$(PIP) install --require-hashes -r $(LOCKS)/runtime.txt
	$(PIP) install --no-deps --no-build-isolation --editable .
	@touch $@

$(VENV)/.test: $(VENV)/.demo $(LOCKS)/test.txt
	@echo "== $(VENV): the test extras, from $(LOCKS)/test.txt"
	$(PIP) install --require-hashes -r $(LOCKS)/test.txt
	@touch $@

# Closed-loop demo on embedded defaults.
demo: $(VENV)/.demo
	$(BIN)/persense demo

# The Debian packages the tests need (a real mosquitto), where missing: apt-get as root, with
# sudo otherwise, its output in $(VENV)/apt.log.
system-packages:
	@bash scripts/system-packages.sh $(VENV)/apt.log $(SYSTEM_PACKAGES)

test: $(VENV)/.test system-packages
	@$(MAKE) --no-print-directory check

# The whole suite with the interpreter in $(BIN): lint, types, tests. The tests run in
# TEST_WORKERS processes (pytest-xdist), a test file to a process: most of the suite's time is
# closed loops waiting on their programs, so two workers halve it on a two-core machine.
TEST_WORKERS ?= 2
check:
	$(BIN)/ruff check planner gcs sim_bridge tests
	$(BIN)/mypy
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile

# The suite against today's newest releases, without the locks, in its own venv: how drift
# in numpy, scipy, pymavlink, ... is found before a user finds it. Not part of .ci/run.
test-latest: system-packages
	@test -x $(LATEST)/bin/python || $(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --disable-pip-version-check --upgrade pip setuptools wheel
	$(LATEST)/bin/python -m pip install --disable-pip-version-check --upgrade \
	  --upgrade-strategy eager --editable '.[test]'
	@$(LATEST)/bin/python -m pip list --disable-pip-version-check --format=freeze \
	  | grep -iE '^(numpy|scipy|pymavlink|aiomqtt|matplotlib)=' | tr '\n' ' '; echo
	@$(MAKE) --no-print-directory check BIN=$(LATEST)/bin

# Regenerate the locks from pyproject.toml and requirements/build.in: after changing a
# dependency there, or to move to newer releases once `make test-latest` passes.
lock: $(VENV)/.build
	$(PIP) install --quiet '$(UV)'
	$(BIN)/uv pip compile --quiet --universal --fork-strategy fewest --python-version 3.11 \
	  --generate-hashes --custom-compile-command 'make lock' \
	  $(LOCKS)/build.in -o $(LOCKS)/build.txt
	$(BIN)/uv pip compile --quiet --universal --fork-strategy fewest --python-version 3.11 \
	  --generate-hashes --custom-compile-command 'make lock' \
	  pyproject.toml --extra test -o $(LOCKS)/test.txt
	$(BIN)/uv pip compile --quiet --universal --fork-strategy fewest --python-version 3.11 \
	  --generate-hashes --custom-compile-command 'make lock' \
	  pyproject.toml -c $(LOCKS)/test.txt -o $(LOCKS)/runtime.txt

lint: $(VENV)/.test
	$(BIN)/ruff check planner gcs sim_bridge tests

typecheck: $(VENV)/.test
	$(BIN)/mypy

bench: $(VENV)/.demo
	$(BIN)/persense bench

campaign: $(VENV)/.demo
	$(BIN)/persense campaign

clean:
	rm -rf $(VENV) $(LATEST) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
