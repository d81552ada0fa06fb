"""A run folder's manifest: what made the folder, and the SHA-256 of every file it holds.

Every ``grasp`` command that writes a folder of results (a run, a sweep, a policy) writes
``manifest.json`` into it last, once its files are all written (:func:`write_manifest`).
:func:`read_manifest` is the one loader: the report and every reader of a folder go through
it, and it refuses, in one line naming the folder, a folder without a manifest (made before
manifests, or not by ``grasp``), a manifest of another schema version, of another kind than
asked, or a file whose bytes are not those the manifest records.

``manifest.json`` (schema version :data:`SCHEMA`) is a JSON object with the fields of
:class:`Manifest`; its ``files`` map paths relative to the folder (``/``-separated) to
SHA-256 hex digests. Digests are of bytes, so a folder copied or moved elsewhere still verifies.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from .atomic import write_json_atomic
from .sim.toolchain import file_digest

SCHEMA = 1
"""Schema version of ``manifest.json`` this code writes and reads [–]; raised when a field changes meaning."""
MANIFEST = "manifest.json"
"""The manifest's file name in a run folder."""
REMADE = "made before manifests (or not by grasp); rerun the command that made it"
"""Why a folder without a manifest is refused: the only honest repair is to make it again."""


class ManifestError(ValueError):
    """A folder whose manifest is missing, of another schema or kind, or does not match its files."""


@dataclass(frozen=True)
class Manifest:
    """What made a run folder and what it holds (``manifest.json``, schema :data:`SCHEMA`)."""

    kind: str
    """What the folder is: the command that made it (``"evaluate"``, ``"sweep-pareto"``,
    ``"train-iql"``, …) or the artifact (``"policy"``); readers ask for a kind."""
    command: str | None
    """The ``grasp`` command line that repeats the run on its own (None where not known)."""
    commit: str | None
    """The git commit of the code that made it (``-dirty``: with uncommitted changes; None outside a checkout)."""
    settings: dict[str, Any]
    """The command's options as plain JSON data (paths as text), defaults included."""
    created_utc: str
    """When the manifest was written, ISO 8601 UTC (``2026-01-31T12:00:00Z``)."""
    files: dict[str, str]
    """``{path relative to the folder: SHA-256 hex}`` of every file the run wrote."""
    run_by: str | None = None
    """The command that ran it, where another (``grasp demo``) ran it for ``command``."""
    smoke: str | None = None
    """Why its figures are no result (episodes shorter than the study's), or None."""
    shipped_from: str | None = None
    """Where in the checkout a copied folder was shipped from (``results/sweep/pareto``), or None."""
    schema: int = SCHEMA
    """Schema version of the manifest [–]."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Anything else the maker recorded (e.g. how a manifest written after the fact was made)."""

    def to_dict(self) -> dict[str, Any]:
        """The fields as ``manifest.json`` holds them, the schema version first."""
        return {"schema": self.schema} | asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str | Path) -> Manifest:
        """The manifest of a parsed ``manifest.json``, or :class:`ManifestError` naming ``where``."""
        if not isinstance(data, dict):
            raise ManifestError(f"{where}: not a manifest (a JSON object), got {type(data).__name__}")
        if data.get("schema") != SCHEMA:
            raise ManifestError(
                f"{where}: manifest schema version {data.get('schema')!r}, this code reads "
                f"version {SCHEMA}; rerun the command that made the folder"
            )
        names = {f.name for f in fields(cls)}
        unknown, missing = sorted(set(data) - names), [n for n in ("kind", "files") if n not in data]
        if unknown or missing:
            raise ManifestError(
                f"{where}: not a manifest of version {SCHEMA} ("
                + "; ".join(
                    ([f"unknown fields {', '.join(unknown)}"] if unknown else [])
                    + ([f"no {', '.join(missing)}"] if missing else [])
                )
                + ")"
            )
        files = data["files"]
        if not (isinstance(files, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in files.items())):
            raise ManifestError(f"{where}: files must map names to SHA-256 digests")
        outside = [k for k in files if Path(k).is_absolute() or ".." in Path(k).parts]
        if outside:  # a digest is of a file of the folder, never of one elsewhere
            raise ManifestError(f"{where}: names a file outside its folder ({outside[0]})")
        defaults: dict[str, Any] = {"command": None, "commit": None, "settings": {}, "created_utc": ""}
        return cls(**(defaults | data))


def code_version(where: str | Path | None = None) -> str | None:
    """``git rev-parse HEAD`` of the checkout holding ``where`` (default: this package), with
    ``-dirty`` when tracked files differ from it; None outside a git checkout."""
    cwd = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None


def _is_temporary(rel: Path) -> bool:
    # hidden files (the write check's, editors') and unfinished atomic writes are no output of the run
    return any(part.startswith(".") for part in rel.parts) or rel.suffix == ".tmp"


def folder_files(folder: str | Path) -> list[str]:
    """Every file under ``folder`` a manifest of it names: all but the manifest, hidden files,
    temporaries, and the subfolders that hold a manifest of their own (runs of their own)."""
    folder = Path(folder)
    own = [p.parent for p in folder.rglob(MANIFEST) if p.parent != folder]
    out = []
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if (
            p.is_file()
            and rel.as_posix() != MANIFEST
            and not _is_temporary(rel)
            and not any(o in p.parents for o in own)
        ):
            out.append(rel.as_posix())
    return out


def write_manifest(
    folder: str | Path,
    kind: str,
    *,
    command: str | None,
    settings: dict[str, Any],
    files: list[str] | None = None,
    commit: str | None = None,
    run_by: str | None = None,
    smoke: str | None = None,
    shipped_from: str | None = None,
    extra: dict[str, Any] | None = None,
) -> Manifest:
    """Write ``folder/manifest.json`` (atomically), after the run's files: ``files`` (paths relative
    to ``folder``; default :func:`folder_files`) with their digests. ``commit``: default the code's."""
    folder = Path(folder)
    digests = {}
    for name in folder_files(folder) if files is None else files:
        d = file_digest(folder / name)
        if d is None:
            raise ManifestError(f"{folder}: cannot record {name} in the manifest: no such file")
        digests[Path(name).as_posix()] = d
    m = Manifest(
        kind=kind,
        command=command,
        commit=commit if commit is not None else code_version(),
        settings=settings,
        created_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        files=digests,
        run_by=run_by,
        smoke=smoke,
        shipped_from=shipped_from,
        extra=extra or {},
    )
    write_json_atomic(folder / MANIFEST, m.to_dict(), default=str)
    return m


def read_manifest(folder: str | Path, kind: str | tuple[str, ...] | None = None, verify: bool = True) -> Manifest:
    """The manifest of ``folder``, checked: of schema :data:`SCHEMA`, of ``kind`` (one or several;
    None: any) and, with ``verify``, every file it names there with its recorded SHA-256.
    Raises :class:`ManifestError` with one line saying what does not match."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise ManifestError(f"{folder}: no such folder")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ManifestError(f"{folder}: no {MANIFEST}: {REMADE}") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ManifestError(
            f"{path}: not readable JSON ({type(exc).__name__}); rerun the command that made the folder"
        ) from None
    m = Manifest.from_dict(data, path)
    wanted = (kind,) if isinstance(kind, str) else kind
    if wanted is not None and m.kind not in wanted:
        raise ManifestError(
            f"{folder}: a {m.kind!r} folder, not {' or '.join(repr(k) for k in wanted)}"
            + (f" (made by `{m.command}`)" if m.command else "")
        )
    if verify:
        for name, want in m.files.items():
            got = file_digest(folder / name)
            if got is None:
                raise ManifestError(f"{folder}: {name}, named in its manifest, is missing")
            if got != want:
                raise ManifestError(
                    f"{folder}: {name} is not the file its manifest records (SHA-256 {got[:12]}…, "
                    f"recorded {want[:12]}…): changed after the run"
                )
    return m


__all__ = [
    "MANIFEST",
    "REMADE",
    "SCHEMA",
    "Manifest",
    "ManifestError",
    "code_version",
    "folder_files",
    "read_manifest",
    "write_manifest",
]
