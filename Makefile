# kpam: two commands on a fresh machine. Each creates or reuses .venv and installs what is missing.
#   make demo   the main job: services as processes, a held-out mug hung on the rack by kPAM, a video under runs/ (SEED=n to replay)
#   make test   the test suite (fast and slow; `make test-fast` skips the slow ones)

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
SYSTEM_PACKAGES := libosmesa6 docker-compose
PYTEST_ARGS ?=

.PHONY: demo test test-fast bench system clean

$(PY):
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

system:
	@if ! dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    (apt-get install -y -q $(SYSTEM_PACKAGES) || (apt-get update -q && apt-get install -y -q $(SYSTEM_PACKAGES))) >/dev/null; \
	  else \
	    echo "note: not root; install $(SYSTEM_PACKAGES) yourself for OSMesa rendering and the compose check"; \
	  fi; \
	fi

demo: system $(STAMP)
	$(VENV)/bin/kpam demo $(if $(SEED),--seed $(SEED))

test: system $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

test-fast: system $(STAMP)
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

bench: system $(STAMP)
	$(PY) -m bench.bus_latency
	$(PY) -m bench.sim_throughput
	$(PY) -m bench.episode_bus_overhead

clean:
	rm -rf $(VENV) runs .pytest_cache
