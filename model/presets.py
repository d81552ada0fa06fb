"""Named plants: a preset is a parameter record and the structural options that go with it.

``paper`` is the paper's model (the defaults of :class:`GraspParams` and
:class:`ModelOptions`). The transmission-realism work adds ``realistic``; the randomised
plants (:mod:`model.randomize`), the env and the command line read the names from
:data:`PRESETS`, so a preset added here is available everywhere without other changes.
"""

from __future__ import annotations

from .dynamics import ModelOptions
from .params import GraspParams

PRESETS: dict[str, tuple[GraspParams, ModelOptions]] = {
    "paper": (GraspParams(), ModelOptions()),
}
"""Preset name → (parameters, structural options)."""


def preset(name: str) -> tuple[GraspParams, ModelOptions]:
    """The parameters and options of a preset, or a ValueError naming the known ones."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown plant preset {name!r}; known: {', '.join(PRESETS)}") from None


__all__ = ["PRESETS", "preset"]
