# The two commands of the README: `make demo` and `make test`. Both create the virtual
# environment at .venv when it is missing or older than pyproject.toml, install the project
# into it, then run.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-from-pyproject
SHELL  := /bin/bash  # pipefail: a failed pip install fails the target although its output is filtered

.PHONY: demo test bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@echo "intentd: setting up $(VENV) (first time about a minute: numpy, scipy, MuJoCo, pinocchio, Zenoh, rerun, the robot models)"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "intentd: upgrading pip"
	@$(PY) -m pip install --quiet --upgrade pip
	@echo "intentd: installing intentd and its dependencies into $(VENV), one line per package"
	@set -o pipefail; $(PY) -m pip install -e '.[dev]' 2>&1 | tee $(VENV)/pip-install.log \
		| awk '/^(Collecting|Successfully installed)/ { print "  " $$0; fflush() }' \
		|| { echo "intentd: pip failed; the end of $(VENV)/pip-install.log:"; tail -20 $(VENV)/pip-install.log; exit 1; }
	@touch $(STAMP)
	@echo "intentd: $(VENV) is ready ($(VENV)/bin/intentd)"

demo: $(STAMP)
	$(VENV)/bin/intentd demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/intentd bench update
	$(VENV)/bin/intentd bench train

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
