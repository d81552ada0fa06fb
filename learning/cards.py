"""A policy card's digests: the SHA-256 of each file it describes, checked before a file is loaded.

A card's figures (its evaluation, its export check) are of one network. Without a digest,
another network of the same shape dropped into the folder would run under them. Every export
writes ``"digests": {file name: SHA-256}`` into the card, and every load compares the file
with it before the file is read; a card from before digests (none recorded) is accepted as
it was.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from grasp_twin.model.sim.toolchain import file_digest

DIGESTED = ("policy.safetensors", "policy.pt", "policy.onnx")
"""The files of a policy folder whose digests a card records (those present)."""


def digests(folder: str | Path, names: tuple[str, ...] = DIGESTED) -> dict[str, str]:
    """``{name: SHA-256}`` of the files of ``folder`` among ``names`` that exist."""
    folder = Path(folder)
    return {n: d for n in names if (d := file_digest(folder / n)) is not None}


def digest_mismatch(file: Path, card: dict[str, Any]) -> str | None:
    """Why ``file`` is not the file its card was written for, or None (it is, or the card records no digest)."""
    recorded = card.get("digests")
    want = recorded.get(file.name) if isinstance(recorded, dict) else None
    if want is None:
        return None
    got = file_digest(file)
    if got != want:
        return (
            f"{file} is not the file its card describes (SHA-256 {str(got)[:12]}…, the card records "
            f"{str(want)[:12]}…): refused before loading it"
        )
    return None


__all__ = ["DIGESTED", "digest_mismatch", "digests"]
