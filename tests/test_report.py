"""The report (`grasp report`, analysis/report.py): built from the small runs `grasp demo` makes,
opened in headless Chromium (every image decoded, no empty table, no console message), its
Markdown twin holding the same tables, and bad input refused in one line."""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest
from typer.testing import CliRunner

from grasp_twin.analysis.report import SMOKE, Figure, Section, Table, build_report, render_html
from grasp_twin.cli.app import app
from grasp_twin.model.manifest import MANIFEST, read_manifest, write_manifest

runner = CliRunner()
SECTIONS = (
    "trajectories",
    "pareto",
    "horizon",
    "paper",
    "realistic",
    "estimator",
    "modes",
    "analysis",
    "hysteresis",
    "friction",
    "scaling",
    "policies",
)


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """``grasp demo`` at 5 steps an episode: every study's run as a smoke run, and the report of them."""
    out = tmp_path_factory.mktemp("demo")
    text = _ok(["demo", "--out", str(out), "--steps", "5"])
    return out, text


@pytest.fixture(scope="module")
def full(demo):
    """The demo's runs plus a closed-loop analysis and a saved policy benchmark (their files as the
    commands write them, made up here), reported again into ``report-full``."""
    out, _ = demo
    point = {
        "theta_rad": 0.1,
        "spectral_radius": 0.9991,
        "least_damped": {"damping": 0.42, "frequency_rad_s": 310.0},
        "margins": {
            "common": {"gain_dB": 12.0, "phase_deg": 55.0},
            "differential": {"gain_dB": None, "phase_deg": 21.0},
        },  # null: no crossover (∞)
        "flags": ["PM differential 21° < 30°"],
        "codes": ["PM differential"],
    }
    (out / "analyze").mkdir()  # the record `grasp analyze lqr --out DIR` writes (oracle/stability.py's summary)
    (out / "analyze" / "analysis.json").write_text(
        json.dumps(
            {
                "seed": 0,
                "thetas_rad": [0.1],
                "thresholds": {"gain_margin_dB": 6.0, "phase_margin_deg": 30.0},
                "loop": {"preset": "paper", "sensors": {"name": "ideal", "channels": "all"}, "estimator": None},
                "controllers": {"lqr": [point]},
                "flagged": {"lqr": 1},
            }
        )
    )
    (out / "analyze-other").mkdir()  # a layout the report does not know: its tables as they are
    (out / "analyze-other" / "analyze.json").write_text(
        json.dumps({"points": [{"controller": "pid", "gain_margin_dB": 9.0, "slowest_eigenvalue": [-1.5, 3.0]}]})
    )
    for folder in ("analyze", "analyze-other"):  # each a run of `grasp analyze`, found by its manifest
        write_manifest(out / folder, "analyze", command=None, settings={})
    (out / "bench").mkdir()
    (out / "bench" / "policy.json").write_text(
        json.dumps(
            {  # the shape of learning.bench.bench_policy's result
                "parameters": 69634,
                "fp32_bytes": 278536,
                "flops": {"total": 139000},
                "calls": 200,
                "threads": 1,
                "runtimes": {
                    "torchscript": {"p50_us": 40.0, "p99_us": 90.0},
                    "onnxruntime": {"p50_us": 20.0, "p99_us": 30.0},
                    "c_inside": {"p50_us": 8.0, "p99_us": 9.0},
                },
                "ratio_vs_torchscript": {"onnxruntime": 2.0, "c_inside": 5.0},
            }
        )
    )
    text = _ok(["report", "--runs", str(out), "--out", str(out / "report-full")])
    return out / "report-full", text


def test_demo_writes_its_runs_and_the_report(demo):
    out, text = demo
    assert "Modes" in text and (out / "controllers.png").stat().st_size > 10_000
    rows = json.loads((out / "controllers.json").read_text())
    assert set(rows) >= {"hold", "pid", "lqr", "mpc", "cmaes-fast"} and all(r["steps"] == 5 for r in rows.values())
    assert (out / "report" / "index.html").is_file() and "xdg-open" in text
    # the runs record the command that would repeat each one on its own, run by the demo
    prov = read_manifest(out / "evaluate" / "realistic-proximal" / "lqr", "evaluate")
    cmd = prov.command
    assert cmd.startswith("grasp evaluate --controller lqr") and "--observation proximal --estimator ekf" in cmd
    assert prov.run_by.startswith("grasp demo") and set(prov.files) == {"evaluation.json", "evaluation.png"}
    assert prov.settings["controller"] == "lqr" and prov.settings["estimator"] == "ekf"
    # shortened by --steps, every study run is printed and recorded as a smoke run
    flat = " ".join(text.split())  # the terminal's line wraps undone
    runs = len(list(out.glob("**/evaluation.json"))) + 3  # and the friction, Pareto and horizon sweeps
    assert flat.count(f"[{SMOKE}: 5 steps an episode, not ") == runs
    assert f"reference 0, 5 ms ({SMOKE}: 5 steps an episode, not 1000)" in flat
    assert "hysteresis, realistic preset: grasp" in flat  # no episodes: never a smoke run
    assert prov.smoke == "5 steps an episode, not 3000"
    # the CMA-ES sweeps' smoke runs ran the oracle at its default budget (the JSON records it), never a
    # shrunk one; their shipped full runs are copied beside them, marked where they were shipped
    from grasp_twin.oracle.cmaes import CMAESSettings

    for name in ("pareto", "horizon"):
        res = json.loads((out / "sweep" / name / f"{name}.json").read_text())
        st, d = res["settings"], CMAESSettings()
        assert res["oracle"] == "cmaes-fast" and (st["popsize"], st["generations"]) == (d.popsize, d.generations)
        prov = read_manifest(out / "shipped" / "sweep" / name, f"sweep-{name}")
        assert prov.shipped_from == f"results/sweep/{name}" and prov.smoke is None
        assert f"shipped full run, sweep {name}: grasp sweep {name}" in text


class _Tables(HTMLParser):
    """The <table>s of a page as lists of rows of cell texts, and every src/href attribute."""

    def __init__(self):
        super().__init__()
        self.tables, self.links, self.tags, self._cell = [], [], [], None

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.links += [(tag, k, v) for k, v in attrs if k in ("src", "href")]
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell)
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def _markdown_tables(text: str) -> list[list[list[str]]]:
    tables, cur = [], None
    for line in text.splitlines():
        if line.startswith("|"):
            cells = [
                html.unescape(c.strip().replace("\\|", "|").replace("]\\(", "]("))
                for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]
            ]
            if all(set(c) <= {"-"} and c for c in cells):
                continue  # the header's rule
            if cur is None:
                cur = []
                tables.append(cur)
            cur.append(cells)
        else:
            cur = None
    return tables


def test_the_markdown_twin_renders_what_a_run_holds_as_text():
    # a run's files are not trusted: a controller or command named with HTML or a link must not
    # become markup in the Markdown twin (a viewer renders raw HTML and links)
    from grasp_twin.analysis.report import Section, Table, render_markdown

    bad = '<img src=x onerror="alert(1)"> [click](javascript:alert(1)) a|b'
    md = render_markdown(bad, [bad], [Section("s", bad, [Table(bad, [bad], [[bad]], [bad]), bad], [bad])], {})
    assert "<img" not in md and "](javascript" not in md and "&lt;img" in md
    table = _markdown_tables(md)
    assert table == [[[bad], [bad]]]  # the cell reads back as the text it was


def test_the_report_has_every_section_and_its_markdown_twin_the_same_tables(full):
    folder, text = full
    page = (folder / "index.html").read_text()
    for key in SECTIONS:
        assert f'<section id="{key}">' in page, key
    parsed = _Tables()
    parsed.feed(page)
    # self-contained: no script, every image a data: URI, every link an anchor of the page
    assert "script" not in parsed.tags and "link" not in parsed.tags
    assert all(v.startswith("data:image/png;base64,") if k == "src" else v.startswith("#") for _, k, v in parsed.links)
    assert all(len(t) >= 2 and all(c.strip() for r in t for c in r[:1]) for t in parsed.tables)  # header + rows
    assert _markdown_tables((folder / "index.md").read_text()) == parsed.tables
    # what the demo made is in; what it cannot make is named with the command that makes it
    for what in (
        "Pareto front",
        "CMA-ES against the horizon",
        "realistic plant, 2 randomised plants",
        "proximal channels only",
        "θ̂_g err mean",
        "loop width",
        "μΦ",
        "paper preset (8 states)",
        "realistic preset (10 states)",
        "GM differential [dB]",
        "flagged: lqr at θ_ref = 0.1 rad: PM",
        "grasp analyze lqr --seed 0 --points 1",
        "gain_margin_dB",
        "-1.5 + 3j",
        "p50 [µs]",
        "grasp-td3",
    ):
        assert html.escape(what) in page, what
    assert "not run yet: <code>grasp study scaling" in page and "scaling" in text
    assert "not run yet: <code>grasp analyze" not in page
    # each table and figure names its command and commit
    assert page.count("made by <code>grasp evaluate --controller") >= 2 * 6  # a table line and a figure each
    assert "commit <code>" in page and len(list((folder / "figures").glob("*.png"))) == page.count("<img ")


def _titles(md: str) -> dict[str, list[str]]:
    """Per ``## section`` of the Markdown, its table headings and figure captions."""
    out: dict[str, list[str]] = {}
    key = ""
    for line in md.splitlines():
        if line.startswith("## "):
            key = line[3:]
            out[key] = []
        elif line.startswith("### ") or (line.startswith("**") and line.rstrip().endswith("**")):
            out[key].append(line)
    return out


def test_the_report_labels_each_smoke_run_and_nothing_else(demo, tmp_path):
    out, _ = demo
    titles = _titles((out / "report" / "index.md").read_text())
    made = [
        k
        for k in titles
        if k.startswith(
            ("Trajectory", "The Pareto", "The horizon", "Comparison", "The estimator", "Every controller against")
        )
    ]
    assert len(made) == 7 and all(titles[k] for k in made)
    bad = [t for k in made for t in titles[k] if (SMOKE in t) == ("shipped result" in t)]  # one label each
    assert not bad, bad
    for k in made[1:3]:  # the Pareto front and the horizon study: the shipped full run and the smoke run
        assert sum("shipped result" in t for t in titles[k]) == 2 and sum(SMOKE in t for t in titles[k]) == 2
    unlabelled = [t for k in titles if k not in made for t in titles[k] if SMOKE in t]
    assert not unlabelled and any(titles[k] for k in titles if k not in made)  # the hysteresis, the modes
    # the same files without the smoke record: a run at its own length, reported without the label
    runs = tmp_path / "runs"
    shutil.copytree(out / "sweep" / "pareto", runs / "pareto")  # the smoke run
    prov = json.loads((runs / "pareto" / MANIFEST).read_text())
    (runs / "pareto" / MANIFEST).write_text(json.dumps(prov | {"smoke": None}))
    build_report(runs, tmp_path / "report", policies=tmp_path / "none")
    md = (tmp_path / "report" / "index.md").read_text()
    assert "### Pareto front (cmaes-fast, λ = 10, ≤ 40 generations, H = 5; 1 reference × 5 steps)" in md
    assert SMOKE not in md


def _chromium() -> str | None:
    return next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)


CHECK = """<script>window.addEventListener("load", function () {
  var r = {images: [], tables: []};
  document.querySelectorAll("img").forEach(function (i) {
    r.images.push({alt: i.alt, ok: i.complete && i.naturalWidth > 0}); });
  document.querySelectorAll("table").forEach(function (t) {
    r.tables.push({rows: t.querySelectorAll("tbody tr").length,
                   empty: Array.from(t.querySelectorAll("td")).filter(function (c) {
                     return !c.textContent.trim(); }).length}); });
  var p = document.createElement("pre"); p.id = "report-check"; p.textContent = JSON.stringify(r);
  document.body.appendChild(p); });</script>"""


def browser_check(page: Path, tmp: Path) -> dict:
    """Open ``page`` in headless Chromium with a checking script added (the report has none):
    each image decoded, each table's rows, and every console message the page caused."""
    exe = _chromium()
    if exe is None:
        if os.environ.get("GRASP_REQUIRE_CHROMIUM"):
            pytest.fail("chromium is not installed, and GRASP_REQUIRE_CHROMIUM is set (CI): see the Makefile's test")
        pytest.skip("chromium is not installed and could not be (`make test` installs Debian's chromium with apt-get)")
    text = page.read_text()
    text = text.replace("style-src 'unsafe-inline'", "style-src 'unsafe-inline'; script-src 'unsafe-inline'")
    harness = page.parent / f"check-{page.name}"
    harness.write_text(text.replace("</body>", CHECK + "</body>"))
    res = subprocess.run(
        [
            exe,
            "--headless",
            "--disable-gpu",
            "--no-sandbox",
            "--no-first-run",
            "--dump-dom",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=10000",
            f"--user-data-dir={tmp / 'chromium-profile'}",
            harness.resolve().as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    m = re.search(r'<pre id="report-check">(.*?)</pre>', res.stdout, re.DOTALL)
    assert m, f"no check result from chromium (exit {res.returncode}): {res.stderr[-2000:]}"
    out = json.loads(html.unescape(m.group(1)))
    out["console"] = [line for line in res.stderr.splitlines() if re.search(r":CONSOLE[:(]", line)]
    return out


def test_the_report_renders_in_chromium(full, tmp_path):
    folder, _ = full
    res = browser_check(folder / "index.html", tmp_path)
    bad = [i["alt"] for i in res["images"] if not i["ok"]]
    assert res["images"] and not bad, bad
    assert res["tables"] and all(t["rows"] > 0 and t["empty"] == 0 for t in res["tables"]), res["tables"]
    assert not res["console"], res["console"]


def test_the_browser_check_sees_a_broken_image_an_empty_table_and_an_external_load(tmp_path):
    # the checks above can fail: the same renderer with a PNG that is not one, a table with no
    # rows, and an image the page's policy refuses (a console message)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG not really")
    sections = [Section("s", "S", [Figure("broken", tmp_path / "bad.png"), Table("empty", ["a [–]"], [])])]
    page = tmp_path / "bad.html"
    page.write_text(
        render_html("t", [], sections).replace(
            "</body>", '<img alt="remote" src="https://example.invalid/x.png"></body>'
        )
    )
    res = browser_check(page, tmp_path)
    assert [i["ok"] for i in res["images"]] == [False, False] and res["tables"] == [{"rows": 0, "empty": 0}]
    assert any("example.invalid" in line for line in res["console"])


def test_an_empty_runs_folder_lists_every_study_as_not_run(tmp_path):
    stale = tmp_path / "report" / "figures" / "evaluate-paper-pid-evaluation.png"  # a figure of a run since removed
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"\x89PNG old")
    res = build_report(tmp_path, tmp_path / "report", policies=tmp_path / "none")
    assert not stale.exists() and not list((tmp_path / "report").rglob("*.tmp"))
    missing = {k for k, s in res["sections"].items() if s["missing"]}
    assert missing == set(SECTIONS) - {"modes"} and res["sections"]["modes"]["tables"] == 2
    md = (tmp_path / "report" / "index.md").read_text()
    assert "not run yet: `grasp sweep pareto" in md and "not run yet: `grasp hysteresis --plant realistic" in md


def test_bad_input_is_one_line_exit_2(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    for args, where in (
        (["--runs", str(tmp_path / "nowhere")], "--runs"),
        (["--runs", str(f)], "--runs"),
        (["--runs", str(tmp_path), "--policies", str(f)], "--policies"),
        (["--runs", str(tmp_path), "--out", str(f)], "--out"),
    ):
        res = runner.invoke(app, ["report", *args])
        assert res.exit_code == 2 and where in res.output and len(res.output.strip().splitlines()) == 1, res.output


@pytest.mark.parametrize("fails", ["render markdown", "render html", "write html"])
def test_a_failure_in_either_page_replaces_neither(tmp_path, monkeypatch, fails):
    """index.md and index.html are rendered, then written to temporaries, then renamed: a
    failure in rendering or writing the second leaves the old pair as it was, and no temporary."""
    from grasp_twin.analysis import report

    runs, out = tmp_path / "runs", tmp_path / "report"
    runs.mkdir()
    out.mkdir()
    (out / "index.md").write_text("old twin\n")
    (out / "index.html").write_text("<p>old page</p>\n")

    def boom(*args, **kwargs):
        raise RuntimeError("injected")

    if fails.startswith("render"):
        monkeypatch.setattr(report, "render_markdown" if fails == "render markdown" else "render_html", boom)
    else:  # the page's temporary is written after the twin's: its write fails
        write_text = Path.write_text
        monkeypatch.setattr(
            Path,
            "write_text",
            lambda self, *a, **k: boom() if self.name.startswith("index.html.") else write_text(self, *a, **k),
        )
    with pytest.raises(RuntimeError, match="injected"):
        build_report(runs, out, policies=tmp_path / "none")
    assert (out / "index.md").read_text() == "old twin\n" and (out / "index.html").read_text() == "<p>old page</p>\n"
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == ["index.html", "index.md"]  # no temporary left
    monkeypatch.undo()
    build_report(runs, out, policies=tmp_path / "none")  # and a build that succeeds replaces both
    assert "not run yet" in (out / "index.md").read_text() and "<html" in (out / "index.html").read_text().lower()
