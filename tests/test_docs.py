"""The documentation: in the repository, in its own words, and generated where it describes the code."""

import re
import runpy
import subprocess
from dataclasses import fields
from pathlib import Path

import pytest
import typer

from grasp_twin.cli.app import app
from grasp_twin.model.params import GraspParams
from grasp_twin.model.task import env as envmod

ROOT = Path(__file__).resolve().parents[1]
GEN = runpy.run_path(str(ROOT / "docs" / "gen" / "reference.py"), run_name="docs_gen")


def _tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    paths = [ROOT / p for p in out.splitlines()]
    return [p for p in paths if p.is_file() and p.suffix not in (".png", ".pt", ".onnx", ".npz", ".so")]


def test_nothing_in_the_repository_points_outside_it_to_a_shared_folder():
    # the project's documents are its own: a user of the repository has no ../shared
    pattern = re.compile(r"\.\./shared\b|(?<![\w.-])shared/")
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for p in _tracked_text_files()
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
        if pattern.search(line)
    ]
    hits = [h for h in hits if not h.startswith("tests/test_docs.py")]
    assert not hits, hits


def test_the_readme_is_a_tour_that_points_into_the_docs():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for target in re.findall(r"\]\((docs/[^)#]+)", readme):  # every link into docs/ names a file that exists
        assert (ROOT / target).is_file(), target
    assert "make demo" in readme and "make test" in readme


def _commands(cmd, path="grasp"):
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, f"{path} {name}")


def test_the_cli_reference_has_every_command_and_option_the_code_has():
    page = GEN["cli_reference"]()
    for path, cmd in _commands(typer.main.get_command(app)):
        if path == "grasp":
            continue
        assert f"`{path}`" in page, path
        for p in cmd.params:
            for opt in getattr(p, "opts", []):
                if opt.startswith("--"):
                    assert opt in page, (path, opt)


def test_the_environment_reference_lists_every_entry_of_both_observations_and_every_setting():
    page = GEN["environment_reference"]()
    for variant, n in (("full", 12), ("proximal", 8)):
        labels = envmod.observation_labels(variant)
        assert len(labels) == n and f"`{variant}`: `Box(({n},), float32)`" in page
        for i, (name, unit) in enumerate(labels):
            assert re.search(rf"^\| {i} \| `{re.escape(name)}` \| .* \| {re.escape(unit)} \|", page, re.M), (
                variant,
                name,
            )
    for f in fields(envmod.EnvConfig):
        assert f"| `{f.name}` |" in page
    assert "GraspForce-v0" in page and "GraspForce-v1" in page
    assert re.search(r"^### Version history", page, re.M) and not re.search(r"^## Version history", page, re.M)


def test_the_env_docstring_tables_agree_with_the_observation_labels():
    """The module docstring's hand-written tables (action, full, proximal, tracking) name the units the code uses."""
    tables, current = [], []
    for line in (envmod.__doc__ or "").splitlines():
        m = re.match(r"^\| (\d+) \| (.+?) \| (.+?) \|$", line.strip())
        if m:
            current.append((int(m.group(1)), m.group(3).strip()))
        elif current:
            tables.append(current)
            current = []
    assert [len(t) for t in tables] == [2, 12, 8, 13]
    for table, variant in zip(tables[1:], ("full", "proximal", "tracking")):
        assert [u for _, u in table] == [u for _, u in envmod.observation_labels(variant)]
        assert [i for i, _ in table] == list(range(len(table)))


def test_the_parameter_reference_lists_every_field_with_its_unit_and_source():
    page = GEN["parameters_reference"]()
    for f in fields(GraspParams):
        row = next((ln for ln in page.splitlines() if ln.startswith(f"| `{f.name}` |")), None)
        assert row is not None, f.name
        assert f"| {f.metadata['unit']} |" in row and f.metadata["source"].split()[0] in row


@pytest.mark.parametrize("page", sorted(GEN["PAGES"]))
def test_each_committed_reference_page_is_what_the_code_generates_now(page):
    committed = (ROOT / "docs" / page).read_text()
    assert committed == GEN["PAGES"][page](), f"docs/{page} is stale: run `make docs-reference`"


def test_field_docs_reads_the_docstring_under_each_field():
    docs = GEN["field_docs"](GraspParams)
    assert docs["R"] == "Armature resistance [Ω]." and set(docs) == {f.name for f in fields(GraspParams)}
