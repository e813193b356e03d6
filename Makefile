# make demo | make test | make lint | make demo-log | make bench | make clean
# The first target run creates .venv and installs the project (and reinstalls when pyproject.toml changes).

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed
SPA := $(VENV)/bin/spa
DEMO := build/demo

.PHONY: demo test lint demo-log bench clean

$(STAMP): pyproject.toml
	@echo "creating $(VENV) and installing spa-estimation with its dependencies from PyPI (first time only, ~1 min)"
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -e '.[test,cosserat]'
	touch $@

# As on the bench: identify the actuator (stiffness, geometry, mounting) on the identification run (312 s), then 20 s of validation-sine
# (the same actuator: seed 1) -> every estimator -> accuracy table, plots and report in build/demo.
demo: $(STAMP)
	@echo "the first run compiles the numba kernels (~1 min, cached afterwards); spa smooth reports it apart from the timings"
	$(SPA) simulate identification -o $(DEMO)/ident.mcap --seed 1
	$(SPA) identify $(DEMO)/ident.mcap -o $(DEMO)/identified.toml
	$(SPA) simulate validation-sine -o $(DEMO)/run.mcap --duration 20 --seed 1
	$(SPA) smooth $(DEMO)/run.mcap --method all --params $(DEMO)/identified.toml -o $(DEMO)/run.est.mcap
	$(SPA) evaluate $(DEMO)/run.mcap $(DEMO)/run.est.mcap --plots $(DEMO)/plots --report $(DEMO)/report.md
	$(SPA) control circle-T5 --feedback fixed-lag --duration 15 --seed 1 -o $(DEMO)/circle.fixed-lag.mcap
	$(SPA) control circle-T5 --feedback static --duration 15 --seed 1 -o $(DEMO)/circle.static.mcap
	$(VENV)/bin/python scripts/plot_control_paths.py $(DEMO)/circle.fixed-lag.mcap $(DEMO)/circle.static.mcap -o $(DEMO)/plots/circle_paths.png

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n 2 -q

# ruff and mypy with the settings of pyproject.toml (the import boundaries are tests: tests/test_architecture.py).
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

# The bundled example log; the same seed and duration give the same file.
demo-log: $(STAMP)
	$(SPA) simulate validation-sine -o logs/demo.mcap --duration 20 --seed 1

bench: $(STAMP)
	$(SPA) bench

clean:
	rm -rf build .pytest_cache *.egg-info
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
