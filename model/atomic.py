"""Files written whole or not at all: a temporary file beside the target, renamed onto it.

Every artifact that a crash, a kill or a concurrent writer must never leave half-written
(generated code and libraries, episode files, checkpoints, trajectory CSVs) goes through
:func:`atomic_path`; ``os.replace`` is atomic within one file system.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path``: renamed onto it if the block succeeds, removed if not."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, newline="")
