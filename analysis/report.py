"""The report: one self-contained HTML page and its Markdown twin, built from run folders.

:func:`build_report` finds the runs of the ``grasp`` commands under a runs folder (the
readers are in :mod:`analysis.report_sections`) and writes ``index.html`` — every figure embedded as a
``data:`` URI, the CSS inline, no script and no external resource (a Content-Security-Policy
forbids them) — and ``index.md``, the same tables with the figures copied to ``figures/``.
Runs are found by their ``manifest.json`` (:mod:`model.manifest`): its kind says what the folder
is, and a folder whose manifest is missing or does not verify is left out with a line saying why.
Each figure and table names the command that made it (recorded in the manifest, else rebuilt
from the settings the JSON records) and the commit it was made at. A section with no run is listed as
"not run yet" with the command that makes it. This module reads files only: it imports
neither the oracles nor the learning code.
"""

from __future__ import annotations

import base64
import html
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from grasp_twin.model.atomic import atomic_path
from grasp_twin.model.manifest import MANIFEST, ManifestError, code_version, read_manifest

SMOKE = "smoke run: figures not representative"
"""The label of a run made only to show that a command works (e.g. ``grasp demo --steps N`` with
episodes shorter than a study's): its figures are no result, and every title of them says so."""


# --- the report's content -----------------------------------------------------------------
@dataclass
class Table:
    title: str
    columns: list[str]
    """Header cells, each ``name [unit]`` where the column holds numbers."""
    rows: list[list[str]]
    made_by: list[str] = field(default_factory=list)
    """Provenance lines (commands, commits) under the table."""


@dataclass
class Figure:
    title: str
    path: Path
    """The PNG on disk."""
    made_by: list[str] = field(default_factory=list)
    small: bool = False
    """Shown narrower (the per-reference bars of an evaluation)."""


@dataclass
class Section:
    key: str
    """Anchor of the section in the page."""
    title: str
    blocks: list[Table | Figure | str] = field(default_factory=list)
    """Tables, figures and paragraphs of plain text, in order."""
    missing: list[str] = field(default_factory=list)
    """Commands that would make what the section lacks ("not run yet")."""


class ReportError(ValueError):
    """The runs folder or the output folder cannot be used."""


# --- provenance ---------------------------------------------------------------------------
git_commit = code_version
"""The commit of the code (:func:`model.manifest.code_version`), as the report names it."""


def recorded(path: Path) -> dict[str, Any]:
    """What the manifest that names ``path`` records of its run (``command``, ``run_by``, ``commit``,
    ``smoke``, ``shipped_from``): that of its folder, or of a folder above it ({} if none names it).
    The report checked the manifest when it found the run; this reads it again, unverified."""
    for folder in list(path.parents)[:3]:  # a run's files lie in its folder or in subfolders of it (plant-k/)
        if not (folder / MANIFEST).is_file():
            continue
        try:
            m = read_manifest(folder, verify=False)
        except ManifestError:
            continue
        if path.relative_to(folder).as_posix() in m.files:
            return m.to_dict()
    return {}


def smoke(path: Path) -> str:
    """`` — smoke run: figures not representative (why)`` for a file its run recorded as a smoke
    run (the suffix of every title of its figures and tables), else ""."""
    why = recorded(path).get("smoke")
    return f" — {SMOKE} ({why})" if why else ""


def shipped(path: Path) -> str:
    """`` — shipped result (where)`` for a file copied from the runs shipped with the checkout
    (``grasp demo`` copies them; its provenance records ``shipped_from``), else ""."""
    where = recorded(path).get("shipped_from")
    return f" — shipped result (`{where}` in the checkout)" if where else ""


def made_by(path: Path, rebuilt: str | None, commit: str | None = None) -> list[str]:
    """Lines naming the command and commit of a file: the recorded command, else ``rebuilt`` from
    its settings; the recorded commit (or ``commit``, e.g. a card's), else "not recorded"; first,
    the smoke-run label where the run recorded one."""
    rec = recorded(path)
    lines = [f"{SMOKE} ({rec['smoke']})"] if rec.get("smoke") else []
    if rec.get("command"):
        lines.append(f"made by `{rec['command']}`" + (f" (run by `{rec['run_by']}`)" if rec.get("run_by") else ""))
        if rebuilt and rebuilt.split()[:2] != rec["command"].split()[:2]:  # made by another command (e.g. a script)
            lines.append(f"the same run on its own: `{rebuilt}`")
    elif rebuilt:
        lines.append(f"made by `{rebuilt}` (rebuilt from the settings in {path.name})")
    c = rec.get("commit") or commit
    lines.append(f"commit `{c}`" if c else "commit not recorded in the run")
    lines.append(f"file `{path}`")
    return ["; ".join(lines)]


# --- formatting ---------------------------------------------------------------------------
def num(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    """A number to ``digits`` significant figures; "–" for None, "n/a" for a non-number."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int) and scale == 1.0:
        return str(v)
    if isinstance(v, (int, float)):
        return f"{scale * v:.{digits}g}"
    return str(v)


def count(n: int, word: str) -> str:
    """``1 reference``, ``2 references``."""
    return f"{n} {word}" + ("" if n == 1 else "s")


def seeds_text(seeds: list[int]) -> str:
    """``A:B`` for a run of consecutive seeds, else ``a,b,c`` (the CLI's two forms)."""
    if seeds and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}:{seeds[-1] + 1}"
    return ",".join(str(s) for s in seeds)


# --- rendering ----------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;
color:#222;line-height:1.45}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}h3{font-size:1.05em}
table{border-collapse:collapse;margin:.5em 0 .3em;font-size:.88em}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #eee}figure.small img{max-width:620px}
figcaption,.made{font-size:.82em;color:#555}code{background:#f5f5f5;padding:0 .2em;font-size:.95em}
.missing{color:#8a4b00}nav li{display:inline;margin-right:1em}
"""
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
"""Content-Security-Policy of the page: images only from data: URIs, inline CSS, no script."""


def _inline(text: str) -> str:
    """Escaped text with `code` spans."""
    parts = re.split(r"`([^`]*)`", text)
    return "".join(f"<code>{html.escape(p)}</code>" if i % 2 else html.escape(p) for i, p in enumerate(parts))


def _png_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def render_html(title: str, meta: list[str], sections: list[Section]) -> str:
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    out += [f'<p class="made">{_inline(m)}</p>' for m in meta]
    out.append(
        "<nav><ul>"
        + "".join(f'<li><a href="#{s.key}">{html.escape(s.title)}</a></li>' for s in sections)
        + "</ul></nav>"
    )
    todo = [(s, m) for s in sections for m in s.missing]
    if todo:
        out.append('<h2 id="not-run">Not run yet</h2><ul class="missing">')
        out += [f"<li>{html.escape(s.title)}: not run yet: {_inline(f'`{m}`')}</li>" for s, m in todo]
        out.append("</ul>")
    for s in sections:
        out.append(f'<section id="{s.key}"><h2>{html.escape(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, Table):
                out.append(
                    f"<h3>{_inline(b.title)}</h3><table><thead><tr>"
                    + "".join(f"<th>{html.escape(c)}</th>" for c in b.columns)
                    + "</tr></thead><tbody>"
                )
                out += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in b.rows]
                out.append("</tbody></table>")
                out += [f'<p class="made">{_inline(m)}</p>' for m in b.made_by]
            elif isinstance(b, Figure):
                cls = ' class="small"' if b.small else ""
                out.append(
                    f'<figure{cls}><img src="{_png_uri(b.path)}" alt="{html.escape(b.title)}">'
                    f"<figcaption><b>{_inline(b.title)}</b><br>"
                    + "<br>".join(_inline(m) for m in b.made_by)
                    + "</figcaption></figure>"
                )
            else:
                out.append(f"<p>{_inline(b)}</p>")
        out += [f'<p class="missing">not run yet: {_inline(f"`{m}`")}</p>' for m in s.missing]
        out.append("</section>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _md_text(text: str) -> str:
    """Text of the runs as Markdown that renders as text: no HTML (``&``, ``<``, ``>`` as entities;
    a Markdown viewer renders raw HTML) and no link (``](`` broken), whatever a run's files hold."""
    return html.escape(str(text), quote=False).replace("](", "]\\(")


def _md_cell(text: str) -> str:
    return " ".join(_md_text(text).replace("|", "\\|").split())


def render_markdown(title: str, meta: list[str], sections: list[Section], figure_names: dict[Path, str]) -> str:
    t = _md_text
    out = [f"# {t(title)}", ""] + [f"{t(m)}  " for m in meta] + [""]
    todo = [(s, m) for s in sections for m in s.missing]
    if todo:
        out += ["## Not run yet", ""] + [f"- {t(s.title)}: not run yet: `{t(m)}`" for s, m in todo] + [""]
    for s in sections:
        out += [f"## {t(s.title)}", ""]
        for b in s.blocks:
            if isinstance(b, Table):
                out += [
                    f"### {t(b.title)}",
                    "",
                    "| " + " | ".join(_md_cell(c) for c in b.columns) + " |",
                    "|" + "---|" * len(b.columns),
                ]
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b.rows]
                out += [""] + [f"- {t(m)}" for m in b.made_by] + [""]
            elif isinstance(b, Figure):
                name = _md_cell(b.title).replace("[", "\\[").replace("]", "\\]")
                out += [f"![{name}](figures/{figure_names[b.path]})", "", f"**{t(b.title)}**  "]
                out += [f"- {t(m)}" for m in b.made_by] + [""]
            else:
                out += [t(b), ""]
        out += [f"not run yet: `{t(m)}`  " for m in s.missing] + ([""] if s.missing else [])
    return "\n".join(out).rstrip() + "\n"


# --- the build ------------------------------------------------------------------------------
def build_report(runs: str | Path, out: str | Path, policies: str | Path | None = None) -> dict[str, Any]:
    """Write ``out/index.html``, ``out/index.md`` and ``out/figures/`` from the run folders under ``runs``.

    ``policies``: the folder of exported policies (their ``card.json``; default: the checkout's
    ``policies/``). Returns the paths written and, per section, what it holds and what is missing.
    Raises :class:`ReportError` if ``runs`` is not a folder.
    """
    from . import report_sections  # noqa: PLC0415 (report_sections imports this module's types: a cycle)

    runs, out = Path(runs), Path(out)
    if not runs.is_dir():
        raise ReportError(f"{runs} is not a folder of runs")
    if policies is None:
        policies = Path(__file__).resolve().parent.parent / "policies"
    sections = report_sections.collect(runs, Path(policies), skip=out)
    commit = git_commit()
    title = "grasp-twin report"
    meta = [
        (
            f"Built {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} by `grasp report --runs {runs} --out {out}`"
            f" at commit `{commit or 'unknown (not a git checkout)'}` from the runs under `{runs}`."
        ),
        (
            "Every figure and table names the command that made it and the commit of that run; rebuild the "
            "page with the same command after adding runs."
        ),
    ]
    figs = [b for s in sections for b in s.blocks if isinstance(b, Figure)]
    names: dict[Path, str] = {}
    for f in figs:
        try:
            rel = f.path.resolve().relative_to(runs.resolve())
        except ValueError:
            rel = Path(f.path.name)
        stem = "-".join(rel.with_suffix("").parts) or "figure"
        name, i = f"{stem}.png", 1
        while name in names.values():
            i += 1
            name = f"{stem}-{i}.png"
        names[f.path] = name
    # both pages rendered before anything is written: a failure in either replaces nothing
    markdown, page = render_markdown(title, meta, sections, names), render_html(title, meta, sections)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for src, name in names.items():
        with atomic_path(out / "figures" / name, suffix=".png") as tmp:
            shutil.copyfile(src, tmp)
    for old in (out / "figures").glob("*.png"):  # figures of runs no longer there are not left behind
        if old.name not in names.values():
            old.unlink()
    # both written to temporaries, then renamed: the Markdown twin first, the page readers open last;
    # a failed write removes both temporaries and replaces neither file (the pair stays a pair)
    with atomic_path(out / "index.html") as html_tmp, atomic_path(out / "index.md") as md_tmp:
        md_tmp.write_text(markdown, newline="")
        html_tmp.write_text(page, newline="")
    return {
        "html": out / "index.html",
        "markdown": out / "index.md",
        "figures": len(figs),
        "commit": commit,
        "sections": {
            s.key: {
                "title": s.title,
                "tables": sum(isinstance(b, Table) for b in s.blocks),
                "figures": sum(isinstance(b, Figure) for b in s.blocks),
                "missing": s.missing,
            }
            for s in sections
        },
    }
