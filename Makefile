# The two commands of the README. Both create .venv if needed and install into it with
# the pinned constraints (torch: CPU build).
PY ?= python3
VENV := .venv
PIP := $(VENV)/bin/pip install -q -c constraints.txt

.PHONY: demo test
$(VENV)/bin/python:
	$(PY) -m venv $(VENV)

demo: $(VENV)/bin/python
	$(PIP) -e .
	$(VENV)/bin/grasp demo

test: $(VENV)/bin/python
	$(PIP) -e ".[test]"
	$(VENV)/bin/python -m pytest -n 2 -q
