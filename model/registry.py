"""Registries: each kind of part found by name in one place.

A :class:`Registry` maps a name to an :class:`Entry`: what builds it, the dataclass of its
settings and one line saying what it is. There is one of each kind, beside what it builds:

| kind | registry |
|---|---|
| controller | :data:`oracle.registry.CONTROLLERS` |
| estimator | :data:`model.estimation.estimator.ESTIMATORS` |
| sensor model | :data:`model.realism.sensors.SENSOR_MODELS` |
| plant preset | :data:`model.realism.presets.PRESETS` |

The specs check their names against it, and the command line writes its ``--help`` and its
"unknown …" refusals from it, so an entry registered anywhere (a plugin module, a test) is
offered and named everywhere without other edits. An entry of a higher package names its
factory and settings as ``"module:attr"``, imported only when built, so a lower package
never imports the higher one (as Gymnasium's registry does for envs).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field
from typing import Any


def load(ref: str) -> Any:
    """The attribute named by ``"module:attr"``, imported now."""
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class Entry:
    """One named part: what builds it, its settings and what it is."""

    name: str
    """What specs and the command line call it (no ``:``, ``,``, ``=`` or space: those separate settings)."""
    factory: Callable[..., Any] | str
    """What builds it (the signature is the kind's), or ``"module:attr"`` of a higher package."""
    description: str
    """One line, for ``--help`` and the reference pages."""
    settings: type | str | None = None
    """The dataclass of its settings (what ``--set`` or ``NAME:key=value`` may change), or
    ``"module:Class"``; None where it has none."""
    defaults: Mapping[str, Any] = field(default_factory=dict)
    """Values that make this entry what it is: a sensor model's figures (fields of its settings),
    a plant preset's records (its factory's arguments)."""

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in ":,= \t\n"):
            raise ValueError(f"a registered name is a word without ':', ',', '=' or spaces, got {self.name!r}")
        if not self.description.strip() or "\n" in self.description:
            raise ValueError(f"{self.name}: the description is one non-empty line, got {self.description!r}")

    @property
    def deferred(self) -> bool:
        """Whether it is built by a higher package (named by ``"module:attr"``)."""
        return isinstance(self.factory, str)

    def load_factory(self) -> Callable[..., Any]:
        return load(self.factory) if isinstance(self.factory, str) else self.factory

    def load_settings(self) -> type | None:
        return load(self.settings) if isinstance(self.settings, str) else self.settings


class Registry(MutableMapping[str, Entry]):
    """Name → :class:`Entry` of one kind, in registration order (the order help lists them in).

    A mapping, so that a test adds an entry for its duration with ``monkeypatch.setitem``.
    """

    def __init__(self, kind: str, entries: Iterable[Entry] = ()) -> None:
        self.kind = kind
        """What an entry is, in messages: "controller", "plant preset"."""
        self._entries: dict[str, Entry] = {}
        for e in entries:
            self.register(e)

    def register(self, entry: Entry) -> Entry:
        """Add ``entry``; a name already taken is refused (unregister it first to replace it)."""
        if entry.name in self._entries:
            raise ValueError(f"a {self.kind} named {entry.name!r} is already registered")
        self._entries[entry.name] = entry
        return entry

    def unregister(self, name: str) -> None:
        self.entry(name)
        del self._entries[name]

    def entry(self, name: str) -> Entry:
        """The entry of ``name``; ValueError naming the choices for an unknown one."""
        if not isinstance(name, str) or name not in self._entries:
            raise ValueError(self.unknown(name))
        return self._entries[name]

    def names(self, where: Callable[[Entry], bool] | None = None) -> tuple[str, ...]:
        """The registered names, those of entries for which ``where`` holds if given."""
        return tuple(n for n, e in self._entries.items() if where is None or where(e))

    def unknown(
        self, name: object, also: Iterable[str] = (), names: Iterable[str] | None = None, kind: str | None = None
    ) -> str:
        """The refusal of an unknown name: ``unknown KIND 'x'; choose one of a, b, c``, the choices being
        ``also`` (values the caller accepts besides, listed first) and ``names`` (default: every entry)."""
        choices = [*also, *(self.names() if names is None else names)]
        return f"unknown {kind or self.kind} {name!r}; choose one of {', '.join(choices)}"

    def listing(self, names: Iterable[str] | None = None) -> str:
        """``name (description), …`` of ``names`` (default: every entry), for help texts."""
        return ", ".join(f"{n} ({self._entries[n].description})" for n in (self.names() if names is None else names))

    # --- the mapping ---------------------------------------------------------------------------
    def __getitem__(self, name: str) -> Entry:
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise KeyError(self.unknown(name)) from None

    def __setitem__(self, name: str, entry: Entry) -> None:
        if not isinstance(entry, Entry) or entry.name != name:
            raise ValueError(f"{self.kind} {name!r}: the value is an Entry of that name, got {entry!r}")
        self._entries[name] = entry

    def __delitem__(self, name: str) -> None:
        del self._entries[name]

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"


__all__ = ["Entry", "Registry", "load"]
