"""Dataset ids, the collection's identity and lock, staged Minari builds, and loading.

A dataset id names a folder under the datasets root (``$MINARI_DATASETS_PATH``), so it is
checked before anything is written: Minari's form ``namespace/name-vN`` (namespace
optional; letters, digits, ``_ . -``; every part starting with a letter or digit, so no
``..``, no hidden or reserved folder, no absolute path), and the folder it names must lie
inside the root. A malformed id used to leave a folder that Minari's own listing then
failed on, which broke every later collection.

Each collection's episode folder (``<root>/_episodes/<id with / as __>``) holds
``collection.json``, the identity of what is recorded there: the env (id, entry point,
configuration), the plant parameters, the oracle with its full settings and the first
reference seed. A rerun with the same identity resumes (and may ask for more episodes);
one with another identity is refused with the fields that differ. A lock
(``fcntl.flock`` on ``.lock``, holding the owner's pid) keeps two collections off one
id: the second is refused at once; the kernel releases the lock when its owner dies.

The Minari dataset is built in a hidden staging folder and moved into place, so a failed
build never leaves a half-written dataset (or a folder Minari cannot list) behind.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import write_json_atomic

ENTRY_POINT = "grasp_twin.model.task.env:GraspForceEnv"
_PART = r"[A-Za-z0-9][A-Za-z0-9_.-]*"
_ID = re.compile(rf"^(?:{_PART}/)*{_PART}-v\d+$")


class DatasetError(ValueError):
    """A dataset id, a dataset or a collection that cannot be used; the message says why."""


class DatasetBusy(DatasetError):
    """Another process is collecting into the same dataset id."""


def datasets_root() -> Path:
    """Where Minari keeps datasets: ``$MINARI_DATASETS_PATH``, default ``./datasets`` (git-ignored)."""
    root = Path(os.environ.setdefault("MINARI_DATASETS_PATH", str(Path("datasets").resolve())))
    root.mkdir(parents=True, exist_ok=True)
    return root


def check_dataset_id(dataset_id: str) -> str:
    """``dataset_id`` if it is a Minari id that stays inside the datasets root; :class:`DatasetError` if not."""
    if not isinstance(dataset_id, str) or not _ID.match(dataset_id) or ".." in dataset_id:
        raise DatasetError(
            f"dataset id {dataset_id!r} is not of the form namespace/name-vN (e.g. grasp/mpc-v0): "
            "letters, digits, '_', '.', '-'; each part starting with a letter or digit"
        )
    root = datasets_root().resolve()
    if not (root / dataset_id).resolve().is_relative_to(root):
        raise DatasetError(f"dataset id {dataset_id!r} leads outside the datasets root {root}")
    return dataset_id


def dataset_path(dataset_id: str) -> Path:
    return datasets_root() / check_dataset_id(dataset_id)


def episodes_folder(dataset_id: str) -> Path:
    """The resumable collection's folder of episode files for ``dataset_id``."""
    return datasets_root() / "_episodes" / check_dataset_id(dataset_id).replace("/", "__")


def dataset_exists(dataset_id: str) -> bool:
    return (dataset_path(dataset_id) / "data").is_dir()


# --- the collection's identity and lock -------------------------------------------------
def check_identity(work: Path, identity: dict[str, Any], legacy: dict[str, Any] | None = None) -> None:
    """Record ``identity`` in ``work/collection.json``, or refuse if the folder holds another one.

    A folder of an older version has ``config.json`` instead (the raw configuration, without
    the episode count): if it equals ``legacy``, the collection is adopted and resumes."""
    file = work / "collection.json"
    old = work / "config.json"
    if not file.exists() and old.exists() and legacy is not None:
        recorded = {k: v for k, v in json.loads(old.read_text()).items() if k != "episodes"}
        if recorded != json.loads(json.dumps(legacy)):
            raise DatasetError(
                f"{work.name} was collected with other settings "
                f"({describe_difference(recorded, legacy)}); use a new dataset id"
            )
        write_json_atomic(file, identity)
    if file.exists():
        try:
            stored = json.loads(file.read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise DatasetError(
                f"{file} is not readable JSON ({exc}): it records what the episodes beside it were "
                "collected with, so they cannot be resumed; use a new dataset id"
            ) from None
        if stored != identity:
            detail = describe_difference(stored, identity)
            raise DatasetError(
                f"{work.name} was collected with other settings ({detail}); use a new dataset id, "
                f"or the recorded settings to resume"
            )
        return
    if any(work.glob("episode_*.npz")):
        raise DatasetError(
            f"{work} holds episodes without a record of their settings (an older collection); use a new dataset id"
        )
    write_json_atomic(file, identity)


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def describe_difference(recorded: dict[str, Any], now: dict[str, Any]) -> str:
    """``"a.b: recorded 1, now 2; …"`` for every (nested) field that differs."""
    r, n = _flatten(recorded), _flatten(now)
    keys = sorted(k for k in r.keys() | n.keys() if r.get(k, "absent") != n.get(k, "absent"))
    return "; ".join(f"{k}: recorded {_short(r.get(k, 'absent'))}, now {_short(n.get(k, 'absent'))}" for k in keys)


def _short(value: Any) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 200 else text[:199] + "…"


@contextmanager
def collection_lock(work: Path) -> Iterator[None]:
    """Hold ``work/.lock`` for one collection; :class:`DatasetBusy` if another process holds it."""
    work.mkdir(parents=True, exist_ok=True)
    fd = os.open(work / ".lock", os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise DatasetBusy(
                f"{work.name} is being collected by another process (pid {owner}); "
                "wait for it to finish, then rerun to resume"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # closing releases the lock


# --- building and loading ---------------------------------------------------------------
def publish_dataset(dataset_id: str, build) -> Any:
    """Run ``build()`` (which creates ``dataset_id`` with Minari) in a hidden staging root, then
    move the result into place, replacing an older build. Returns what ``build`` returned."""
    root = datasets_root()
    target = dataset_path(dataset_id)
    staging = root / f".staging-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    old_env = os.environ["MINARI_DATASETS_PATH"]
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
        build()
    finally:
        os.environ["MINARI_DATASETS_PATH"] = old_env
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        trash = root / f".trash-{os.getpid()}"
        if target.exists():
            os.replace(target, trash)
        os.replace(staging / dataset_id, target)
        shutil.rmtree(trash, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return load_minari(dataset_id)


def load_minari(dataset_id: str):
    """The Minari dataset ``dataset_id``; :class:`DatasetError` naming where it looked if there is none."""
    import minari

    if not dataset_exists(dataset_id):
        raise DatasetError(
            f"no dataset {dataset_id!r} in {datasets_root()} (set MINARI_DATASETS_PATH or run "
            f"`grasp collect --out {dataset_id}`)"
        )
    return minari.load_dataset(dataset_id)


def episodes_digest(episodes: list[dict[str, np.ndarray]]) -> str:
    """SHA-256 over every episode's observations, actions, rewards and end flags, in order."""
    h = hashlib.sha256()
    for ep in episodes:
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            a = np.ascontiguousarray(ep[key])
            h.update(f"{key}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def dataset_description(dataset_id: str) -> dict[str, Any]:
    """What `grasp collect` recorded of a dataset (Minari's ``description``, JSON): the env's
    id and settings (``env_config``: observation, sensors, reward, …), the plant, the oracle;
    :class:`DatasetError` if the dataset records none (not collected by `grasp collect`)."""
    raw = load_minari(dataset_id).storage.metadata.get("description")
    try:
        described = json.loads(raw) if raw else None
    except json.JSONDecodeError:
        described = None
    if not isinstance(described, dict) or not isinstance(described.get("env_config"), dict):
        raise DatasetError(
            f"dataset {dataset_id!r} records no env settings (description); collect it with `grasp collect`"
        )
    return described


def load_episodes_of(dataset_id: str) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]]:
    """The episodes of a dataset, and its identity for run records: id, episode and step counts, digest."""
    from .offline import episodes_from_minari

    episodes = episodes_from_minari(load_minari(dataset_id))
    return episodes, {
        "id": dataset_id,
        "episodes": len(episodes),
        "transitions": int(sum(len(e["actions"]) for e in episodes)),
        "digest": episodes_digest(episodes),
    }
