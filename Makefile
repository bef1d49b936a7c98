# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv with the CPU torch 2.13.0 first, so the project's torch range is already met.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test test-slow bench clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip setuptools wheel
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[dev]"
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/moca3d demo

test: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

test-slow: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m slow

clean:
	rm -rf $(VENV) demo_out
