# The README's two commands (demo, test), and what CI adds (lint, test-portable, docs). Each creates
# .venv if needed and installs into it with the pinned constraints (torch: CPU build).
PY ?= python3
VENV := .venv
PIP := $(VENV)/bin/pip install -q -c constraints.txt

.PHONY: demo test test-portable lint lint-types docs docs-reference chromium
$(VENV)/bin/python:
	$(PY) -m venv $(VENV)

demo: $(VENV)/bin/python
	$(PIP) -e .
	$(VENV)/bin/grasp demo

test: $(VENV)/bin/python chromium
	$(PIP) -e ".[test]"
	$(VENV)/bin/python -m pytest -n 2 -q

# The C-equality tests (simulator backends, generated C, the policies' C against TorchScript)
# once more with the portable build (-march=x86-64-v2, no contraction): what a user on
# another x86-64 CPU, or one who sets GRASP_PORTABLE=1, runs.
test-portable: $(VENV)/bin/python
	$(PIP) -e ".[test]"
	GRASP_PORTABLE=1 $(VENV)/bin/python -m pytest -n 2 -q tests/test_toolchain.py tests/test_build.py \
	  tests/test_simulate.py tests/test_codegen.py tests/test_cexport.py

# Lint, format check and types (pyproject.toml's [tool.ruff] and [tool.mypy]). mypy reads the
# installed layout: build/typing/grasp_twin with the package's folders linked in as package-dir maps them.
PACKAGE_DIRS := model oracle learning analysis cli
lint: $(VENV)/bin/python
	$(PIP) -e ".[lint]"
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(MAKE) -s lint-types

# mypy alone (the pre-commit hook): the package's folders linked into build/typing/grasp_twin
lint-types:
	rm -rf build/typing && mkdir -p build/typing/grasp_twin
	ln -s $(CURDIR)/grasp_twin/*.py build/typing/grasp_twin/
	for d in $(PACKAGE_DIRS); do ln -s $(CURDIR)/$$d build/typing/grasp_twin/$$d; done
	$(VENV)/bin/mypy

# The reference pages generated from the code (CLI, environment, parameters), rewritten in docs/reference/.
docs-reference: $(VENV)/bin/python
	$(PIP) -e .
	$(VENV)/bin/python docs/gen/reference.py docs

# The documentation site, built strict (a broken link, anchor or missing page fails) into build/site.
docs: $(VENV)/bin/python
	$(PIP) -e ".[docs]"
	NO_MKDOCS_2_WARNING=1 DISABLE_MKDOCS_2_WARNING=true $(VENV)/bin/mkdocs build --strict

# The report's test opens it in headless Chromium (Debian's package): installed here when it is
# missing and apt-get can be run (root); otherwise that test skips and says why.
chromium:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 || \
	      { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; } || \
	      echo "chromium could not be installed: the report's browser test will skip (and fail under CI)"; \
	    else echo "chromium is missing and apt-get cannot install it here: the report's browser test will skip"; fi; }
