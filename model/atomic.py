"""Files written whole or not at all: a temporary file beside the target, renamed onto it.

Every artifact that a crash, a kill or a concurrent writer must never leave half-written
(generated code and libraries, episode files, checkpoints, exports, trajectory CSVs, JSON
and TOML) goes through :func:`atomic_path`; ``os.replace`` is atomic within one file
system. The file gets the permissions an ordinary ``open(path, "w")`` would give,
0666 less the process's umask (``tempfile.mkstemp`` alone makes it 0600).
"""

from __future__ import annotations

import glob
import json
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    # os.umask only reads by writing; the lock keeps threads of this process from seeing the 0 in between
    with _UMASK_LOCK:
        mask = os.umask(0)
        os.umask(mask)
    return mask


STALE_AFTER = 3600.0
"""Age beyond which a temporary of a write that never finished is removed [s] (a process killed
with SIGKILL cleans up nothing; no write here takes an hour)."""


def _remove_stale(path: Path, suffix: str) -> None:
    """Temporaries of earlier writes of ``path`` that were killed before their rename."""
    now = time.time()
    for old in path.parent.glob(f"{glob.escape(path.name)}.*{glob.escape(suffix)}"):
        middle = old.name[len(path.name) + 1 : len(old.name) - len(suffix)]
        try:  # mkstemp's names only: name + "." + 8 random characters + suffix
            if len(middle) == 8 and "." not in middle and now - old.stat().st_mtime > STALE_AFTER:
                old.unlink()
        except OSError:
            pass


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path``: renamed onto it if the block succeeds, removed if not.
    Temporaries that earlier killed writes of ``path`` left behind (older than
    :data:`STALE_AFTER`) are removed first."""
    path = Path(path)
    _remove_stale(path, suffix)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=suffix)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, newline="")


def write_json_atomic(path: str | Path, obj: Any, **dump_kwargs: Any) -> None:
    """``obj`` as indented JSON (a trailing newline), written atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, **dump_kwargs) + "\n")
