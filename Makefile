# Two commands for a fresh machine:
#   make demo   set up, then weigh 15 mg of flour on the simulated lab
#   make test   set up, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SYSTEM_PACKAGES := libusb-1.0-0 graphviz socat chromium chromium-driver
ROOMS := controller drivers models statecharts
# The strict editable install links each module file into build/, so mypy and editors resolve
# `powderbot.*`; re-link whenever a module is added, moved or removed.
MODULES := $(sort $(shell find $(ROOMS) -name '*.py' -not -path '*/__pycache__/*' 2>/dev/null))
LAYOUT_STAMP := $(VENV)/.layout-$(word 1,$(shell echo '$(MODULES)' | md5sum))

.PHONY: demo test bench mutate system venv clean

# The diagram is drawn whatever the dose: an out-of-tolerance dose is an outcome to show, not a reason
# to stop the demo. The weighing's exit code (0 ok, 1 out of tolerance, ...: `powderbot weigh --help`)
# ends the recipe, so make reports it ("Error 1") and itself exits 2 when it is not 0.
demo: venv
	@$(BIN)/powderbot weigh --material flour --target-mg 15; status=$$?; \
	$(BIN)/powderbot statechart --format svg --out out/statechart.svg && \
	echo "statechart diagram: out/statechart.svg"; exit $$status

# mypy runs with pyproject's [tool.mypy] (strict, with its stated exceptions) on the rooms, then on
# tests/ with the same flags: the tests are type-checked as strictly as the code they test.
# pytest-xdist spreads the tests over the machine's cores (`-n auto`); no test shares a port, a file
# or a clock with another, so any order and any split gives the same verdicts.
test: venv
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy $(addprefix -p powderbot.,$(ROOMS))
	$(BIN)/mypy tests
	$(BIN)/python -m pytest -q -n auto

bench: venv
	$(BIN)/python bench/run_all.py

# Mutation testing (mutmut 3) of the decision modules, each against its own tests, under nice:
# prints the kill rate per module (docs/mutation.md). About 12 min on two shared cores; not in CI.
# `make mutate MUTATE="safety daemon"` runs only those modules.
MUTATE ?=
mutate: venv
	nice -n 10 $(BIN)/python tools/mutate.py $(MUTATE)

# System libraries: libusb for pyrealsense2, graphviz for diagrams, socat for the gripper tests.
system:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq $$missing; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq $$missing; fi; \
	fi

venv: system $(VENV)/.installed $(LAYOUT_STAMP)

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]' --config-settings editable_mode=strict
	touch $@

$(LAYOUT_STAMP): $(VENV)/.installed
	rm -f $(VENV)/.layout-*
	$(BIN)/pip install -q --no-deps -e . --config-settings editable_mode=strict
	touch $@

clean:
	rm -rf $(VENV) out build
