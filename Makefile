# gatewayd — everything a fresh machine needs: `make demo` runs the main job, `make test` the tests.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed
SETUP  ?= arm7
DURATION ?=
PORT    ?=

.PHONY: install demo test test-slow fuzz bench check-units clean

install: $(STAMP)

$(STAMP): pyproject.toml setup.py estimators/_momentum.c gatewayd/_canio.c gatewayd/_codec.c \
         gatewayd/_state.c gatewayd/_vector.h drivers/cia402/_update.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# The embedded default: daemon + simulator over virtual CAN, publishing on tcp/127.0.0.1:7450
# (PORT=N: on tcp/127.0.0.1:N instead).
demo: $(STAMP)
	$(BIN)/gatewayd demo $(SETUP) $(if $(DURATION),--duration $(DURATION)) $(if $(PORT),--listen tcp/127.0.0.1:$(PORT))

# Lint (ruff, pyproject [tool.ruff]), then unit, fault, fuzz and HIL tests (HIL on udp_multicast
# always; on vcan0 when it exists).
test: $(STAMP)
	$(BIN)/ruff check .
	GATEWAYD_REQUIRE_KERNELS=1 $(BIN)/python -m pytest -q -rs

# The long suites (pytest marker `slow`: tests/hil/test_fleet.py, tests/hil/test_docs_commands.py,
# ≈ 3 min), kept out of `make test`'s 6-minute budget; .ci/run runs them after it.
test-slow: $(STAMP)
	GATEWAYD_REQUIRE_KERNELS=1 $(BIN)/python -m pytest -q -rs -m slow

# The fuzz suites of `make test` (tests/unit/test_fuzz_paths.py, test_fbg_frames.py), long:
# FUZZ_EXAMPLES examples per suite (150 in make test).
FUZZ_EXAMPLES ?= 5000
fuzz: $(STAMP)
	GATEWAYD_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) FBG_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) \
	  $(BIN)/python -m pytest -q -rs tests/unit/test_fuzz_paths.py tests/unit/test_fbg_frames.py

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

check-units:
	bash systemd/check-units.sh

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .hypothesis
