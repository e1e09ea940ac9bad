# The two commands of the README: `make demo` and `make test`. Both create the virtual
# environment at .venv when it is missing or older than pyproject.toml, install the project
# into it, then run.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-from-pyproject

.PHONY: demo test bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/intentd demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/intentd bench update
	$(VENV)/bin/intentd bench train

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
