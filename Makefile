# Two commands for a newcomer (see README.md):
#   make demo   set up .venv (Python 3.11) and run ns-process-data glob3r on the embedded
#               synthetic scene (or on IMAGES=path/to/images)
#   make test   run the test suite
PYTHON ?= python3.11
VENV := .venv

.PHONY: setup demo test lint

$(VENV)/.installed: pyproject.toml
	@command -v uv >/dev/null 2>&1 || $(PYTHON) -m pip install --quiet uv
	uv venv --allow-existing -p $(PYTHON) $(VENV)
	@# --compile-bytecode: what pip does on every install (uv leaves it out by default); without it
	@# each new process compiles the modules it imports (seconds of every run's start-up).
	uv pip install --compile-bytecode -p $(VENV)/bin/python -e ".[dev,ray]"
	@# uv installs packages in parallel, so nerfstudio's own ns-process-data script may be written
	@# after ours; reinstalling glob3r-ns alone writes our scripts last (see README).
	uv pip install -p $(VENV)/bin/python --no-deps --reinstall-package glob3r-ns -e .
	@touch $@

setup: $(VENV)/.installed

IMAGES ?=
demo: setup
	$(VENV)/bin/ns-process-data glob3r --output-dir outputs/demo $(if $(IMAGES),--data $(IMAGES))

test: setup
	$(VENV)/bin/python -m pytest

lint: setup
	$(VENV)/bin/ruff check .
