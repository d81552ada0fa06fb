"""The package's layers: model → oracle → learning → analysis (not oracle) → cli, with no cycle in cli."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """Absolute module names imported by a file (relative imports resolved within its package)."""
    package = ".".join(("grasp_twin", *path.relative_to(ROOT).parent.parts))  # model/task/env.py: grasp_twin.model.task
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                mod = f"{base}.{node.module}" if node.module else base
                out |= {mod} | ({f"{base}.{a.name}" for a in node.names} if not node.module else set())
            else:
                out.add(node.module or "")
    return out


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("model", ("grasp_twin.oracle", "grasp_twin.learning", "grasp_twin.analysis", "grasp_twin.cli")),
        ("oracle", ("grasp_twin.learning", "grasp_twin.analysis", "grasp_twin.cli")),
        ("analysis", ("grasp_twin.oracle", "grasp_twin.learning", "grasp_twin.cli")),
    ],
)
def test_a_lower_package_never_imports_a_higher_one(folder, forbidden):
    bad = {f"{p.name}: {m}" for p in (ROOT / folder).rglob("*.py") for m in _imports(p) if m.startswith(forbidden)}
    assert not bad


def test_the_command_modules_import_only_common_and_the_app_imports_both():
    main, learn, app = (_imports(ROOT / "cli" / f"{m}.py") for m in ("main", "learn", "app"))
    assert "grasp_twin.cli.learn" not in main and "grasp_twin.cli.main" not in learn
    assert "grasp_twin.cli.common" in main and "grasp_twin.cli.common" in learn
    assert {"grasp_twin.cli.main", "grasp_twin.cli.learn", "grasp_twin.cli.demo"} <= app
    # the demo composes main's commands; no command module imports it back
    for m in ("main", "learn", "common"):
        assert "grasp_twin.cli.demo" not in _imports(ROOT / "cli" / f"{m}.py"), m


def test_the_parallel_map_lives_in_model():
    from grasp_twin.model.parallel import parallel_map
    from grasp_twin.oracle import evaluate as _  # noqa: F401

    assert parallel_map(abs, [-1, 2], workers=1) == [1, 2]
    assert not (ROOT / "oracle" / "parallel.py").exists()
