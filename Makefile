# A newcomer types `make demo` (the main job) and `make test` (everything CI checks).
# Both create the virtual environment in .venv from scratch when it is missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint format experiment bench scenarios soak clean system-tools

# Debian tools the tests use, as command:package: iptables (random packet loss on a test host's
# link, tests/netns.py; this kernel has no netem), chromium and its driver (the live view in a
# real browser, tests/test_view_browser.py). Installed when missing and permitted (root); without
# root the tests that need them say why they skip.
DEBIAN_TOOLS := iptables:iptables chromium:chromium chromedriver:chromium-driver
system-tools:
	@missing=""; for pair in $(DEBIAN_TOOLS); do command -v $${pair%%:*} >/dev/null || missing="$$missing $${pair#*:}"; done; \
	if [ -n "$$missing" ] && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,ur,bench,view,record]'
	touch $(STAMP)

# The main job: sim robot, planner and perception over loopback Zenoh, the printer approach, and
# the live view in a browser (its address is printed); the cell stays up for it until Ctrl-C.
# DEMO_ARGS=--camera: the obstacles from the sim's depth camera instead of the scene file.
DEMO_ARGS ?=
demo: $(STAMP)
	$(BIN)/python -m aapf_service.demo --out results/demo --stay $(DEMO_ARGS)

# The paper's experiment, offline (figures and tables in results/paper).
experiment: $(STAMP)
	$(BIN)/python -m aapf_service.experiments paper --out results/paper

# The benchmarks (not tests): results/bench/*.json and plots; docs/performance.md quotes them.
bench: $(STAMP)
	$(BIN)/python -m aapf_service.bench --out results/bench

# The scenario benchmark against NEO (not a test; hours on two cores): results/scenarios,
# docs/scenarios.md quotes it. SCENARIOS_ARGS="--per-family 3" for a shorter run.
SCENARIOS_ARGS ?=
scenarios: $(STAMP)
	$(BIN)/python -m aapf_service.scenarios --out results/scenarios $(SCENARIOS_ARGS)

# The integration tests (processes, Zenoh, end to end, deployment) ten times in a row (they must
# never flake).
soak: $(STAMP) system-tools
	for i in 1 2 3 4 5 6 7 8 9 10; do $(BIN)/python -m pytest -q -m integration || exit 1; done

lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .
	$(BIN)/mypy

# In-process tests (simulated clocks) on both cores, then the real-time integration tests alone:
# processes sharing the cores with other tests would measure the machine, not the product.
# (The Debian tools install while pip sets up the environment and lint runs: -j2.)
test:
	$(MAKE) -j2 lint system-tools
	$(BIN)/python -m pytest -n 2 --dist worksteal -m "not integration"
	$(BIN)/python -m pytest -m integration

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) results .pytest_cache .mypy_cache .ruff_cache .hypothesis
