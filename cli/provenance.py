"""What made a run folder: the ``grasp`` command line that repeats it, read from the running
command's click context, and the manifest that records it with the commit, the options and the
files' digests (:mod:`grasp_twin.model.manifest` writes and reads it).

The one part of the manifest that only the command line knows; everything else is the model's.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer

from .common import jsonable


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as JSON in ``path`` (atomically); the folder's manifest, written by :func:`record_run`
    once the command's files are all written, records what made it."""
    from grasp_twin.model.atomic import write_text_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(obj, indent=2, default=jsonable) + "\n")


def invocation() -> str | None:
    """The running ``grasp`` command as a command line: its subcommands and the options and arguments
    given on the command line (defaults left out), or None outside a command."""
    import importlib
    import shlex

    # the click that runs the commands: typer's vendored copy (typer ≥ 0.20), or click itself
    pkg = typer.Context.__mro__[1].__module__.rpartition(".")[0]
    core, ctx = (
        importlib.import_module(f"{pkg}.core"),
        importlib.import_module(f"{pkg}.globals").get_current_context(silent=True),
    )
    chain = []
    while ctx is not None:
        chain.append(ctx)
        ctx = ctx.parent
    if not chain:
        return None
    words = ["grasp"]
    for c in reversed(chain[:-1]):  # the root's name is the program's, whatever it was called
        words.append(c.info_name or "")
        for p in c.command.params:
            if c.get_parameter_source(p.name) is not core.ParameterSource.COMMANDLINE:
                continue
            value = c.params.get(p.name)
            values = list(value) if isinstance(value, (list, tuple)) else [value]
            if getattr(p, "param_type_name", "option") == "argument":
                words += [str(v) for v in values]
            elif getattr(p, "is_flag", False):
                words.append(max(p.opts if value else (p.secondary_opts or p.opts), key=len))
            else:
                words += [w for v in values for w in (max(p.opts, key=len), str(v))]
    return shlex.join(words)


_COMMIT: list[str | None] = []
_AS_COMMAND: list[tuple[str | None, str | None, dict[str, Any] | None]] = []


@contextmanager
def provenance_as(
    command: str | None, smoke: str | None = None, settings: dict[str, Any] | None = None
) -> Iterator[None]:
    """Record the runs written inside as made by ``command`` (the equivalent command line of a run
    that another command, such as ``grasp demo``, makes) with ``settings`` (its options), and the
    running command as ``run_by`` (None: the running command's own); ``smoke``: why the run is a
    smoke run (its figures not representative), recorded in its manifest."""
    _AS_COMMAND.append((command, smoke, settings))
    try:
        yield
    finally:
        _AS_COMMAND.pop()


def _command_settings() -> dict[str, Any]:
    """The running command's options, defaults included, as plain data ({} outside a command)."""
    import importlib

    pkg = typer.Context.__mro__[1].__module__.rpartition(".")[0]  # typer's vendored click, or click itself
    ctx = importlib.import_module(f"{pkg}.globals").get_current_context(silent=True)
    return dict(ctx.params) if ctx is not None else {}


def _plain(o: Any) -> Any:
    """An option's value as JSON data: arrays and numbers as :func:`jsonable` makes them, anything else as text."""
    try:
        return jsonable(o)
    except TypeError:
        return str(o)


def record_run(
    folder: Path, kind: str, files: Sequence[Path | str] | None = None, settings: dict[str, Any] | None = None
) -> Path:
    """Write ``folder/manifest.json`` (:mod:`model.manifest`): ``kind``, the command line that repeats
    the run, the commit, the options, and the SHA-256 of ``files`` (paths in ``folder``; default
    every file there). Called once, after a command's last file is written."""
    from grasp_twin.model.manifest import code_version, write_manifest

    try:
        command = invocation()
    except Exception:  # noqa: BLE001 (a command line not recovered is recorded as unknown, never fatal)
        command = None
    if not _COMMIT:
        _COMMIT.append(code_version())
    as_command, smoke, as_settings = _AS_COMMAND[-1] if _AS_COMMAND else (None, None, None)
    if settings is None:
        settings = as_settings if as_settings is not None else _command_settings()
    names = (
        None
        if files is None
        else [(Path(f).relative_to(folder) if Path(f).is_relative_to(folder) else Path(f)).as_posix() for f in files]
    )
    write_manifest(
        folder,
        kind,
        command=as_command or command,
        run_by=command if as_command else None,
        smoke=smoke,
        settings=json.loads(json.dumps(settings, default=_plain)),
        files=names,
        commit=_COMMIT[0],
    )
    return folder / "manifest.json"
