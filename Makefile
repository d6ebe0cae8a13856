# somlab — every target creates .venv itself on a fresh machine.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
HOST    := 127.0.0.1
PORT    := 5000
DASHBOARD_PORT := 8080
PG_PORT := 5433
PG_ALLOW :=
# make reproduce-paper: the overnight profile, Coin to the paper's 3M (23.9 worker-hours,
# 12.0 h here idle with 2 workers, by its dry run; docs/DECISIONS.md); PROFILE=paper is the
# paper's scale (its dry run says how many workers finish it in 24 h)
PROFILE ?= overnight
WORKERS ?= 2
# make test: test processes (pytest-xdist; tests/conftest.py keeps a module on one of them)
TEST_WORKERS ?= 2
# the stores somlab writes by default: $SOMLAB_HOME, else this folder (somlab/tracking/store.py)
HOME_DIR = $${SOMLAB_HOME:-$(CURDIR)}

.PHONY: install venv-install test lint format ui dashboard servers reproduce-paper reproduce-quick bench clean

install: $(STAMP)

# Two makes at once (make ui and make dashboard, after a pull that changed pyproject.toml)
# would run two pip installs into one venv, and one fails: the install holds a lock, and the
# make that waited for it finds the venv installed.
$(STAMP): pyproject.toml
	mkdir -p $(VENV) && flock $(VENV)/.install-lock $(MAKE) --no-print-directory venv-install

# the CPU build of torch first: a bare requirement would pull a CUDA build of several GB
venv-install:
	@if [ -f $(STAMP) ] && [ $(STAMP) -nt pyproject.toml ]; then \
		echo "$(VENV) installed meanwhile by another make"; \
	else \
		set -ex; \
		test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV); \
		$(BIN)/pip install --quiet --upgrade pip; \
		$(BIN)/pip install --quiet torch==2.13.0; \
		$(BIN)/pip install --quiet -e '.[dev]'; \
		touch $(STAMP); \
	fi

# make lint: ruff, and the import layers (import-linter on importlinter.toml; its report only
# when a contract is broken; docs/ARCHITECTURE.md, "The map of the house")
lint: $(STAMP)
	$(BIN)/ruff check somlab tests studies analysis benchmarks experiments tools
	$(BIN)/ruff format --check somlab tests studies analysis benchmarks experiments tools
	@if out=$$($(BIN)/lint-imports --no-cache --no-logo importlinter.toml 2>&1); then \
		echo "import layers: $$(echo "$$out" | grep '^Contracts:')"; \
	else echo "$$out"; echo "make lint: an import against the layers (importlinter.toml)"; exit 1; fi

format: $(STAMP)
	$(BIN)/ruff format somlab tests studies analysis benchmarks experiments tools
	$(BIN)/ruff check --fix somlab tests studies analysis benchmarks experiments tools

# --no-loadscope-reorder: the groups in the order tests/conftest.py gives them, longest first
# (xdist's own order is by number of tests, which put the PostgreSQL group last)
test: lint
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

# MLflow 3 opens in its GenAI view: workflowType=machine_learning shows the training runs.
# A busy machine answers uvicorn's 5 s health check late: allow it 120 s.
ui: $(STAMP)
	@echo "MLflow UI: http://$(HOST):$(PORT)/#/experiments?workflowType=machine_learning (charts: Step = episodes)"
	UVICORN_TIMEOUT_WORKER_HEALTHCHECK=$${UVICORN_TIMEOUT_WORKER_HEALTHCHECK:-120} \
	$(BIN)/mlflow ui --backend-store-uri "$${MLFLOW_TRACKING_URI:-sqlite:///$(HOME_DIR)/mlflow.db}" \
		--host $(HOST) --port $(PORT)

# a journal file that does not exist yet is created empty (optuna-dashboard wants a file)
dashboard: $(STAMP)
	storage="$${OPTUNA_STORAGE:-$(HOME_DIR)/optuna.journal}"; \
	case "$$storage" in *://*) ;; *) touch "$$storage" ;; esac; \
	$(BIN)/optuna-dashboard "$$storage" --host $(HOST) --port $(DASHBOARD_PORT)

# PostgreSQL (the queue and the tracking store) and an MLflow tracking server serving the
# artifacts, for workers on several machines; in the foreground, Ctrl-C stops both
# (tools/servers.sh; PORT, PG_PORT and HOST as for make ui; PG_ALLOW: networks let in to
# PostgreSQL with the password, README "Many machines")
servers: $(STAMP)
	HOST=$(HOST) PORT=$(PORT) PG_PORT=$(PG_PORT) PG_ALLOW=$(PG_ALLOW) bash tools/servers.sh

reproduce-paper: $(STAMP)
	$(BIN)/somlab reproduce --profile $(PROFILE) --workers $(WORKERS)

reproduce-quick: $(STAMP)
	$(BIN)/somlab reproduce --profile quick --workers $(WORKERS)

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
