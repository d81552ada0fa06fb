# Optional local hooks, the same checks as `make lint` (CI runs that, not pre-commit).
# `pip install pre-commit && pre-commit install`; the versions match constraints.txt.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  # mypy needs the project's dependencies and the linked layout that `make lint` builds, so it
  # runs from the project's environment (the `lint` extra: mypy==2.5.0) over the whole package.
  - repo: local
    hooks:
      - id: mypy
        name: mypy
        entry: make -s lint-types
        language: system
        types: [python]
        pass_filenames: false
