# Two commands for a fresh machine:
#   make demo   set up, then weigh 15 mg of flour on the simulated lab
#   make test   set up, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SYSTEM_PACKAGES := libusb-1.0-0 graphviz socat

.PHONY: demo test bench system venv clean

demo: venv
	$(BIN)/powderbot weigh --material flour --target-mg 15
	$(BIN)/powderbot statechart --format svg --out out/statechart.svg
	@echo "statechart diagram: out/statechart.svg"

test: venv
	$(BIN)/ruff check .
	$(BIN)/mypy controller drivers models statecharts
	$(BIN)/python -m pytest -q

bench: venv
	$(BIN)/python bench/run_all.py

# System libraries: libusb for pyrealsense2, graphviz for diagrams, socat for the gripper tests.
system:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq $$missing; \
	  else sudo apt-get update -qq && sudo apt-get install -y -qq $$missing; fi; \
	fi

venv: system $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

clean:
	rm -rf $(VENV) out
