"""What the learning command modules (:mod:`grasp_twin.cli.learn`, :mod:`grasp_twin.cli.policy`) share:
a progress bar, and the one-line refusals (exit status 2) of settings, datasets, runs and run folders."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.progress import Progress

from .common import console

MAX_UPDATES = 100_000_000
"""Most gradient updates or env steps of a training run [–]: 100 times the paper's 10⁶ updates."""


def progress_bar(total: int, label: str):
    """A transient bar of ``total`` and its task, which the command advances as the work reports."""
    bar = Progress(console=console, transient=True)
    return bar, bar.add_task(label, total=total)


def refuse(message: str, option: str | None = None) -> NoReturn:
    """A user error: one line naming the problem, exit status 2."""
    text = " ".join(str(message).split())
    typer.echo(f"Error: {option + ': ' if option else ''}{text}", err=True)
    raise typer.Exit(2)


def overrides(cls: type, pairs: list[str] | None) -> dict[str, Any]:
    """``--set NAME=VALUE`` pairs as the field types of the settings record ``cls``."""
    from grasp_twin.model.settings import parse_value

    out: dict[str, Any] = {}
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        if not sep:
            refuse(f"expected NAME=VALUE, got {pair!r}", "--set")
        try:
            out[name] = parse_value(cls, name, value)
        except ValueError as exc:
            refuse(str(exc), "--set")
    return out


def make(cls: type, overrides: dict[str, Any], option: str = "--set"):
    try:
        return cls(**overrides)
    except (ValueError, TypeError) as exc:
        refuse(str(exc), option)


def dataset_episodes(dataset_id: str, option: str):
    """The episodes and identity of a dataset, or a one-line refusal."""
    from grasp_twin.learning.datasets import DatasetError, load_episodes_of

    try:
        return load_episodes_of(dataset_id)
    except DatasetError as exc:
        refuse(str(exc), option)


def iql_start(init: Path, folder: Path, marker: str | None = "run.json"):
    """The IQL run an online stage starts from, its dataset with identity, and ``folder`` checked
    writable (``marker``: the file its own folders hold, see ``_writable``): each a one-line
    refusal naming its option."""
    from grasp_twin.learning.runs import RunError, load_run

    try:
        iql = load_run(init, kind="iql")
    except RunError as exc:
        refuse(str(exc), "--init")
    eps, ident = dataset_episodes(iql.dataset["id"], "--init (its dataset)")
    writable(folder, "--out", marker)
    return iql, eps, ident


def task_env(iql, ident: dict[str, Any]):
    """The env an online stage from ``iql`` acts in (:func:`learning.taskenv.online_task_env`), or a refusal."""
    from grasp_twin.learning.datasets import DatasetError
    from grasp_twin.learning.taskenv import online_task_env

    try:
        return online_task_env(ident["id"], int(iql.record["settings"].get("history", 0)))
    except DatasetError as exc:
        refuse(str(exc), "--init (its dataset)")


def writable(folder: Path, option: str, marker: str | None = None) -> None:
    """An output folder that can be written, or a refusal before the work starts. ``marker``: the
    file this command's own folders hold (``run.json`` of a run); a folder with files but
    without it is another command's, and is refused rather than written into."""
    if folder.exists() and not folder.is_dir():
        refuse(f"{folder} is a file, not a folder", option)
    if marker and folder.is_dir() and not (folder / marker).exists():
        other = sorted(p.name for p in folder.iterdir())
        if other:
            refuse(
                f"{folder} holds {', '.join(other[:3])}{'…' if len(other) > 3 else ''} and no {marker}: another "
                f"command's folder, not written into; give a new folder",
                option,
            )
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        refuse(f"cannot create {folder} ({exc.strerror})", option)
    if not os.access(folder, os.W_OK | os.X_OK):
        refuse(f"{folder} is not writable", option)
