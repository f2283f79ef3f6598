# Two entry points that work on a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: install demo lint test bench migrate clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

demo: install
	$(VENV)/bin/badgetrack demo

migrate: install
	$(VENV)/bin/badgetrack migrate

# Static checks (configured in pyproject.toml); `make test` runs them first, so CI fails on a finding.
lint: install
	$(VENV)/bin/ruff check app fusion ingest bench tests
	$(VENV)/bin/mypy app fusion ingest

test: install lint
	$(PY) -m pytest $(PYTEST_ARGS)

bench: install
	$(PY) bench/ekf.py
	$(PY) bench/accuracy.py
	$(PY) bench/gnss_on_demand.py
	$(PY) bench/gnss_pareto.py
	$(PY) bench/track_read.py
	$(PY) bench/track_api.py

clean:
	rm -rf $(VENV) .pytest_cache badgetrack.db
