# The two commands of the README. Both create .venv if needed and install into it with
# the pinned constraints (torch: CPU build).
PY ?= python3
VENV := .venv
PIP := $(VENV)/bin/pip install -q -c constraints.txt

.PHONY: demo test chromium
$(VENV)/bin/python:
	$(PY) -m venv $(VENV)

demo: $(VENV)/bin/python
	$(PIP) -e .
	$(VENV)/bin/grasp demo

test: $(VENV)/bin/python chromium
	$(PIP) -e ".[test]"
	$(VENV)/bin/python -m pytest -n 2 -q

# The report's test opens it in headless Chromium (Debian's package): installed here when it is
# missing and apt-get can be run (root); otherwise that test skips and says why.
chromium:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 || \
	      { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } || \
	      echo "chromium could not be installed: the report's browser test will skip (and fail under CI)"; \
	    else echo "chromium is missing and apt-get cannot install it here: the report's browser test will skip"; fi; }
