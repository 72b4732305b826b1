# mcgru — what a user can do. `make help` lists the targets.
# Every target creates the project's virtual environment first when it is missing.

CASE    ?= linear
MODEL   ?= mcgru
PRESET  ?= paper
# make tune: successive halving whose last rung is PRESET's own schedule (the paper's by default),
# the case's rung ladder from configs/search_space.yaml unless RUNGS="8x5 4x15 3" is given, by
# WORKERS processes of DEVICES each (default: 1 worker on every core); TIMEOUT=s stops it starting
# trainings after that (default none: the ladder bounds it; tuning/README.md, "What a study costs")
RUNGS   ?=
TIMEOUT ?=
WORKERS ?= 1
DEVICES ?=
STRATEGY ?=
# make train TUNED=1: the tuned config that `make tune` with the same variables writes (the study
# on PRESET; the default's values, with a message, when the default won there); TUNED=Q: of the
# study on preset Q
TUNED   ?=
SET     ?=
RUNS    ?=
VENV    ?= .venv
# make fragility: the PGA stripes (g; default: 6 spread over the run's trained range), the records
# (a set or a folder of .AT2 files) and the output folder
STRIPES ?=
RECORDS ?= farfield
FRAGILITY_OUT ?= fragility-$(CASE)
# the home's store folder, <MCGRU_HOME or the project root>/mlruns (mcgru.platform.home), whatever folder make runs in
STORE_DIR = $(shell $(PY) -c 'from mcgru.platform import home; print(home.store_folder())')
# make ui: the local store the UI serves (default: mcgru's own, as `mcgru train` uses it), on
# 127.0.0.1:UI_PORT; `mlflow ui` gets it in its environment, never on a command line (ps shows those
# to every user: give a database password in the environment, UI_STORE=... make ui, not after make)
UI_STORE ?=
UI_PORT  ?= 5000
# make server: the shared MLflow tracking server (README "Beyond one machine", mcgru.tracking.server);
# on an address other than loopback it runs MLflow's basic-auth app, the admin's password from
# $MLFLOW_AUTH_ADMIN_PASSWORD or SERVER_PASSWORD_FILE, or refuses to start unless SERVER_OPEN=1
SERVER_STORE     ?= sqlite:///$(STORE_DIR)/mlflow.db
SERVER_ARTIFACTS ?= $(STORE_DIR)/artifacts
SERVER_HOST      ?= 127.0.0.1
SERVER_PORT      ?= 5000
SERVER_PASSWORD_FILE ?=
SERVER_OPEN      ?=
SERVER_OPTS      ?=
PYTHON  ?= python3
# torch is installed first and on its own: the CPU wheel on these machines' disk by default;
# set TORCH_SPEC (e.g. TORCH_SPEC='torch>=2.4') to use another build.
TORCH_SPEC ?= torch==2.13.0

PY    := $(VENV)/bin/python
MCGRU := $(VENV)/bin/mcgru
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

TRAIN_FLAGS = --model $(MODEL) --preset $(PRESET) \
	$(if $(DEVICES),--devices $(DEVICES)) $(if $(STRATEGY),--strategy $(STRATEGY)) \
	$(if $(TUNED),--tuned $(if $(filter 1,$(TUNED)),$(PRESET),$(TUNED))) $(foreach s,$(SET),--set $(s))

.DEFAULT_GOAL := help
.PHONY: help venv lint test test-long test-slow data train compare tune ui server bench gpu-check fragility clean

help: ## list the targets
	@awk 'BEGIN {FS = ":.*## "} /^[a-z-]+:.*## / {printf "  make %-10s %s\n", $$1, $$2}' $(MAKEFILE_LIST)
	@echo "  variables: CASE=linear|bouc_wen|column|frame MODEL=mcgru|gru|lstm|gru_static|lstm_static PRESET=paper|quick|smoke"

# $(STAMP): mcgru and what it needs to run (data, train, compare, tune, ui, server, bench);
# $(TEST_STAMP): its test extras on top (test, test-slow, ui-check, gpu-check). Each is redone
# when pyproject.toml changes, and only then.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -m pip install -q --upgrade pip
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e .
	@touch $@

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install -q -e ".[test]"
	@touch $@

venv: $(TEST_STAMP) ## create .venv and install mcgru with its test extras (idempotent)

lint: $(TEST_STAMP) ## ruff over the code (its settings in pyproject.toml); make test runs it first
	$(PY) -m ruff check mcgru tests scripts

test: lint ## run the test suite (fast presets; well inside CI's time) after make lint
	$(PY) -m pytest -n 2 --dist loadfile -m "not slow and not long" -q

test-long: $(TEST_STAMP) ## the robustness tests marked long (concurrency, signals, server restarts, authentication, the UI, two nodes, a killed study process); CI runs them after make test
	$(PY) -m pytest -m long -q

test-slow: $(TEST_STAMP) ## run the paper-scale checks marked slow
	$(PY) -m pytest -m slow -q

data: $(STAMP) ## build (or find) the cached dataset: make data CASE=bouc_wen PRESET=paper
	$(MCGRU) data $(CASE) --preset $(PRESET)

train: $(STAMP) ## train and log an MLflow run: make train CASE=column MODEL=mcgru PRESET=paper
	$(MCGRU) train $(CASE) $(TRAIN_FLAGS)

compare: $(STAMP) ## the paper's GRU/LSTM vs MC-GRU comparison: make compare CASE=bouc_wen (or RUNS="ID ID ..." of existing runs)
	$(MCGRU) compare $(CASE) $(if $(RUNS),--runs $(RUNS),--preset $(PRESET))

tune: $(STAMP) ## Optuna successive halving up to the paper schedule (column: ~2 h on 2 cores): make tune CASE=column [RUNGS="8x5 4x15 3" TIMEOUT=s WORKERS= DEVICES= PRESET=]
	$(MCGRU) tune $(CASE) --model $(MODEL) --preset $(PRESET) $(if $(RUNGS),--rungs $(RUNGS)) \
		$(if $(TIMEOUT),--timeout $(TIMEOUT)) --workers $(WORKERS) $(if $(DEVICES),--devices $(DEVICES))

ui: export UI_STORE := $(UI_STORE)
ui: $(STAMP) ## the MLflow UI on 127.0.0.1:5000 over mcgru's store, or UI_STORE=sqlite:///... as train prints (UI_PORT=)
	@$(PY) -c 'import os; from mcgru.tracking import ui; ui.serve_ui(os.environ.get("UI_STORE") or None, $(UI_PORT))'

.PHONY: ui-check
ui-check: $(TEST_STAMP) ## the MLflow UI in headless Chromium (a smoke comparison) -> screenshots in ui-check/
	MCGRU_UI_SCREENSHOTS=ui-check $(PY) -m pytest -q -s tests/test_ui.py

# the stores reach `mcgru server` in its environment, as MLflow's command line reads them, never on
# a command line: SERVER_STORE may hold a database password (give it in the environment, not after make)
server: export MLFLOW_BACKEND_STORE_URI = $(SERVER_STORE)
server: export MLFLOW_ARTIFACTS_DESTINATION = $(SERVER_ARTIFACTS)
server: $(STAMP) ## MLflow tracking server: SERVER_HOST=0.0.0.0 (needs MLFLOW_AUTH_ADMIN_PASSWORD, SERVER_PASSWORD_FILE= or SERVER_OPEN=1) SERVER_PORT= SERVER_STORE= SERVER_ARTIFACTS=
	@$(MCGRU) server --host $(SERVER_HOST) --port $(SERVER_PORT) \
		$(if $(SERVER_PASSWORD_FILE),--password-file '$(SERVER_PASSWORD_FILE)') \
		$(if $(filter-out 0,$(SERVER_OPEN)),--open) $(if $(SERVER_OPTS),-- $(SERVER_OPTS))

fragility: $(STAMP) ## fragility curves of the test structures of the latest paper-scale run, checked against the simulator: make fragility CASE=column [STRIPES="0.1 0.2 ..." RECORDS=farfield]
	$(MCGRU) fragility --latest $(CASE) --test-structures --records $(RECORDS) $(if $(STRIPES),--stripes $(STRIPES)) \
		--check --out $(FRAGILITY_OUT)

bench: $(STAMP) ## speed benchmarks: MC-GRU vs GRU training step, surrogate vs simulator per response -> bench.json
	$(MCGRU) bench --out bench.json

gpu-check: $(TEST_STAMP) ## on a CUDA machine: the fused scan against the CPU scan, bf16 + DDP, then bench -> gpu-check/
	PYTHON=$(PY) bash scripts/gpu_check.sh gpu-check

clean: ## remove caches of the tests (keeps data/, mlruns/ and .venv)
	rm -rf .pytest_cache build *.egg-info
