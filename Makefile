# FES Station — developer entry points. `make serve` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install serve test lint bench figures ui-screenshots clean

install: $(STAMP)

# Re-install only when the lock or the project metadata changes (idempotent).
$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --require-hashes -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation --config-settings editable_mode=compat -e .
	touch $(STAMP)

# The station with simulated devices: API on :8000, status page on :8080, data in ./var.
serve: install
	$(BIN)/fes-station serve

# The wall-clock budgets (marker `timing`, tests/budgets.py) run on their own, one at a time,
# after the rest; a selection without any (exit status 5: nothing collected) passes that step.
# PYTEST_ARGS narrows both steps, e.g. `make test PYTEST_ARGS=tests/control_core`.
PYTEST_ARGS ?=
test: install
	$(BIN)/python -m pytest -m "not timing" $(PYTEST_ARGS)
	$(BIN)/python -m pytest -m timing $(PYTEST_ARGS) || test $$? -eq 5

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

bench: install
	$(BIN)/python bench/control_step.py
	$(BIN)/python bench/simulate.py

# The README's figures: the paper's Figs. 5-7 regenerated.
figures: install
	$(BIN)/fes-station simulate demo --out var/figures
	cp var/figures/torque-without-extension/figure.png docs/figures/fig5-without-extension.png
	cp var/figures/torque-with-extension/figure.png docs/figures/fig6-with-extension.png
	cp var/figures/angle/figure.png docs/figures/fig7-angle-control.png

# The clinician UI's screenshots in docs/, taken by its browser tests (needs chromium).
ui-screenshots: install
	FES_UI_SCREENSHOTS=1 $(BIN)/python -m pytest tests/web/test_browser_ui.py -q

clean:
	rm -rf $(VENV) var out .pytest_cache .ruff_cache .hypothesis
