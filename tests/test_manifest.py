"""Run folders under one contract (model/manifest.py): every command that writes a folder writes a
manifest naming its files, one loader refuses a mismatch in one line, and the report finds runs by
their manifests' kinds, not by file names."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from grasp_twin.analysis.report import build_report
from grasp_twin.cli.app import app
from grasp_twin.model.manifest import MANIFEST, SCHEMA, Manifest, ManifestError, read_manifest, write_manifest

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _ok(args: list[str]) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.output


def _run(tmp_path: Path) -> Path:
    folder = tmp_path / "run"
    (folder / "sub").mkdir(parents=True)
    (folder / "a.json").write_text('{"x": 1}\n')
    (folder / "sub" / "b.csv").write_text("V_1,V_2\n1,2\n")
    (folder / ".grasp-write-check.x").write_text("")  # hidden: no output of the run
    return folder


def test_a_manifest_round_trips_and_names_every_file_of_the_run(tmp_path):
    folder = _run(tmp_path)
    m = write_manifest(
        folder,
        "evaluate",
        command="grasp evaluate --out run",
        settings={"steps": 3, "out": "run"},
        commit="abc123",
        smoke="why",
    )
    assert set(m.files) == {"a.json", "sub/b.csv"} and all(len(d) == 64 for d in m.files.values())
    data = json.loads((folder / MANIFEST).read_text())
    assert next(iter(data)) == "schema" and data["schema"] == SCHEMA
    again = read_manifest(folder, "evaluate")
    assert again == m and Manifest.from_dict(m.to_dict(), "here") == m
    assert again.created_utc.endswith("Z") and again.settings == {"steps": 3, "out": "run"}
    # bytes are digested, not paths: a copy elsewhere verifies
    shutil.copytree(folder, tmp_path / "copy")
    assert read_manifest(tmp_path / "copy", ("simulate", "evaluate")).files == m.files


def test_each_mismatch_is_refused_in_one_line(tmp_path):
    folder = _run(tmp_path)

    def refused(match: str, kind: str | None = None) -> str:
        with pytest.raises(ManifestError, match=match) as exc:
            read_manifest(folder, kind)
        assert "\n" not in str(exc.value) and str(folder) in str(exc.value)
        return str(exc.value)

    assert "rerun the command" in refused("no manifest.json: made before manifests")
    write_manifest(folder, "simulate", command="grasp simulate --out run", settings={})
    assert "made by `grasp simulate --out run`" in refused("a 'simulate' folder, not 'evaluate'", "evaluate")
    refused("not 'sweep-pareto' or 'sweep-horizon'", ("sweep-pareto", "sweep-horizon"))
    (folder / "sub" / "b.csv").write_text("V_1,V_2\n1,3\n")
    refused(r"sub/b.csv is not the file its manifest records \(SHA-256 .*…, recorded .*…\): changed after the run")
    assert read_manifest(folder, verify=False).kind == "simulate"  # unverified, for a label only
    (folder / "sub" / "b.csv").unlink()
    refused("sub/b.csv, named in its manifest, is missing")
    data = json.loads((folder / MANIFEST).read_text())
    for other, match in (
        ({"schema": SCHEMA + 1}, f"schema version {SCHEMA + 1}, this code reads version {SCHEMA}"),
        ({"schema": None}, "schema version None"),
        ({"files": {"../a.json": "0" * 64}}, r"names a file outside its folder \(../a.json\)"),
        ({"color": "red"}, "unknown fields color"),
    ):
        (folder / MANIFEST).write_text(json.dumps(data | other))
        refused(match)
    (folder / MANIFEST).write_text("{")
    refused("not readable JSON")


def _manifest(folder: Path, kind: str) -> Manifest:
    m = read_manifest(folder, kind)
    assert m.command and m.command.startswith("grasp ") and m.commit != "", m
    return m


def test_every_command_that_writes_a_folder_writes_a_manifest_of_its_files(tmp_path):
    d = tmp_path
    _ok(["simulate", "--controller", "hold", "--steps", "5", "--out", str(d / "sim")])
    m = _manifest(d / "sim", "simulate")
    assert set(m.files) == {"trajectory.csv", "metrics.json", "episode.png"} and m.settings["steps"] == 5
    assert m.command.startswith("grasp simulate") and "--steps 5" in m.command
    _ok(
        [
            "simulate",
            "--controller",
            "hold",
            "--steps",
            "3",
            "--plant",
            "realistic",
            "--plants",
            "2",
            "--out",
            str(d / "sims"),
        ]
    )
    assert {f.split("/")[0] for f in _manifest(d / "sims", "simulate").files} == {"plant-0", "plant-1"}
    _ok(
        [
            "evaluate",
            "--controller",
            "hold",
            "--seeds",
            "1000",
            "--steps",
            "4",
            "--workers",
            "1",
            "--out",
            str(d / "ev"),
        ]
    )
    m = _manifest(d / "ev", "evaluate")
    assert set(m.files) == {"evaluation.json", "evaluation.png"} and m.settings["controller"] == "hold"
    _ok(
        [
            "sweep",
            "friction",
            "--controllers",
            "pid,lqr",
            "--mu-phi",
            "0,0.1",
            "--seeds",
            "1000",
            "--steps",
            "3",
            "--workers",
            "1",
            "--out",
            str(d / "fr"),
        ]
    )
    assert set(_manifest(d / "fr", "sweep-friction").files) == {"friction.json", "friction.png"}
    _ok(["hysteresis", "--plant", "realistic", "--period", "0.5", "--out", str(d / "hy")])
    assert set(_manifest(d / "hy", "hysteresis").files) == {"hysteresis.json", "hysteresis.png"}
    _ok(["analyze", "lqr", "--points", "1", "--out", str(d / "an")])
    assert set(_manifest(d / "an", "analyze").files) == {"analysis.json"}
    _ok(["codegen", "--out", str(d / "cg")])
    assert {"Makefile", "example.c"} <= set(_manifest(d / "cg", "codegen").files)
    (d / "none").mkdir()
    _ok(["report", "--runs", str(d), "--out", str(d / "rep"), "--policies", str(d / "none")])
    assert {"index.html", "index.md"} <= set(_manifest(d / "rep", "report").files)
    # the report of them found each run by its manifest
    md = (d / "rep" / "index.md").read_text()
    assert "single episodes (`grasp simulate`)" in md and "closed loop at rest points" in md
    for made in ("grasp hysteresis", "grasp sweep friction", "grasp evaluate --controller lqr  (and pid"):
        assert f"not run yet: `{made}" not in md, made


def test_the_report_finds_runs_by_their_manifests_not_by_file_names(tmp_path):
    runs = tmp_path / "runs"
    shutil.copytree(ROOT / "results" / "sweep" / "pareto", runs / "pareto")  # a run with its manifest
    # the same file in a folder without a manifest (a run from before manifests), and inside a run of another
    # kind whose manifest does not name it: neither is read
    (runs / "old").mkdir()
    shutil.copy(runs / "pareto" / "pareto.json", runs / "old" / "pareto.json")
    shutil.copytree(runs / "pareto", runs / "horizon-run")
    data = json.loads((runs / "horizon-run" / MANIFEST).read_text())
    (runs / "horizon-run" / MANIFEST).write_text(json.dumps(data | {"kind": "sweep-horizon", "files": {}}))
    # and a run whose figure was changed after it was made
    shutil.copytree(runs / "pareto", runs / "tampered")
    (runs / "tampered" / "pareto.png").write_bytes(b"not the figure")
    build_report(runs, tmp_path / "report", policies=tmp_path / "none")
    md = (tmp_path / "report" / "index.md").read_text()
    assert md.count("### Pareto front") == 1 and "runs/pareto/pareto.json" in md
    assert f"left out `{runs / 'old'}`: no manifest.json: made before manifests" in md
    assert f"`{runs / 'horizon-run' / 'pareto.json'}`: not named by the manifest of its 'sweep-horizon' run" in md
    assert f"left out `{runs / 'tampered'}`: pareto.png is not the file its manifest records" in md


def test_the_shipped_folders_carry_manifests_that_verify():
    for folder in [*(ROOT / "results" / "sweep").iterdir(), *(ROOT / "policies").iterdir()]:
        m = read_manifest(folder, ("sweep-pareto", "sweep-horizon", "policy"))
        assert m.commit and m.command and set(m.files) == {p.name for p in folder.iterdir() if p.name != MANIFEST}
