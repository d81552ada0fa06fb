"""Typed, validated settings records: one field factory and one check for every dataclass.

Every settings record (controllers, environment, collection, training) declares its fields
with :func:`setting`, giving the unit and the admissible range beside the default, and
calls :func:`validate` in ``__post_init__``. The field's annotation is its type: ``int``,
``float``, ``bool``, ``str``, a ``Literal[...]`` of choices, or any of these ``| None``.
:func:`parse_value` turns a command-line string into that type, so ``--set horizon=2.5``
is refused the same way ``Settings(horizon=2.5)`` is::

    @dataclass(frozen=True)
    class MPCSettings:
        horizon: int = setting(5, "control steps", min=1)
        \"\"\"Prediction horizon H [control steps].\"\"\"

        def __post_init__(self) -> None:
            validate(self)
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints


class SettingError(ValueError):
    """A settings value of the wrong type or outside its range; the message names field, unit and value."""


def setting(
    default: Any,
    unit: str = "–",
    *,
    min: float | None = None,
    max: float | None = None,
    min_inclusive: bool = False,
    max_inclusive: bool = True,
) -> Any:
    """A dataclass field with its unit and range: ``min < value`` (``≤`` if ``min_inclusive``), ``value ≤ max``."""
    return dataclasses.field(
        default=default,
        metadata={"unit": unit, "min": min, "max": max, "min_inclusive": min_inclusive, "max_inclusive": max_inclusive},
    )


def _unit(f: dataclasses.Field[Any]) -> str:
    unit: str = f.metadata.get("unit", "–")
    return unit


def _split_optional(tp: Any) -> tuple[Any, bool]:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _check_type(owner: str, f: dataclasses.Field[Any], tp: Any, value: Any) -> Any:
    base, optional = _split_optional(tp)
    where = f"{owner}.{f.name}"
    if value is None:
        if optional:
            return None
        raise SettingError(f"{where} must not be None [{_unit(f)}]")
    if get_origin(base) is Literal:
        choices = get_args(base)
        if value not in choices:
            raise SettingError(f"{where} must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if base is bool:
        if not isinstance(value, bool):
            raise SettingError(f"{where} must be true or false, got {type(value).__name__} {value!r}")
        return value
    if base is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SettingError(f"{where} must be an integer [{_unit(f)}], got {type(value).__name__} {value!r}")
        return value
    if base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SettingError(f"{where} must be a real number [{_unit(f)}], got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise SettingError(f"{where} must be finite [{_unit(f)}], got {value!r}")
        return float(value)
    if base is str:
        if not isinstance(value, str):
            raise SettingError(f"{where} must be a string, got {type(value).__name__} {value!r}")
        return value
    return value  # other types (tuples, records) are checked by the owner's own __post_init__


def validate(obj: Any) -> None:
    """Check every field of a frozen dataclass by its annotated type and its :func:`setting` range.

    Integers given for a ``float`` field are stored as floats. Raises :class:`SettingError`.
    """
    owner = type(obj).__name__
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = _check_type(owner, f, hints[f.name], getattr(obj, f.name))
        if value is not getattr(obj, f.name):
            object.__setattr__(obj, f.name, value)
        if value is None or isinstance(value, (bool, str)) or not isinstance(value, (int, float)):
            continue
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if lo is not None:
            ok = value >= lo if f.metadata.get("min_inclusive") else value > lo
            if not ok:
                rel = "≥" if f.metadata.get("min_inclusive") else ">"
                raise SettingError(f"{owner}.{f.name} must be {rel} {lo:g} [{_unit(f)}], got {value!r}")
        if hi is not None:
            ok = value <= hi if f.metadata.get("max_inclusive", True) else value < hi
            if not ok:
                rel = "≤" if f.metadata.get("max_inclusive", True) else "<"
                raise SettingError(f"{owner}.{f.name} must be {rel} {hi:g} [{_unit(f)}], got {value!r}")


def parse_value(cls: type, name: str, text: str) -> Any:
    """A command-line string as the type of ``cls``'s field ``name`` (then :func:`validate` checks the range).

    ``"none"``/``"null"`` gives None for optional fields; numbers are read as JSON, so
    ``horizon=abc`` and ``horizon=2.5`` are refused for an ``int`` field, ``sigma0=NaN``
    for a ``float`` one.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        raise SettingError(f"{cls.__name__}: unknown setting {name!r}; known: {', '.join(sorted(fields))}")
    tp, optional = _split_optional(get_type_hints(cls)[name])
    unit = _unit(fields[name])
    if optional and text.strip().lower() in ("none", "null"):
        return None
    if tp is str or (get_origin(tp) is Literal and all(isinstance(c, str) for c in get_args(tp))):
        return text
    if tp is bool:
        low = text.strip().lower()
        if low in ("true", "1", "yes"):
            return True
        if low in ("false", "0", "no"):
            return False
        raise SettingError(f"{cls.__name__}.{name} must be true or false, got {text!r}")
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        if tp in (int, float):
            kind = "an integer" if tp is int else "a real number"
            raise SettingError(f"{cls.__name__}.{name} must be {kind} [{unit}], got {text!r}") from None
        return text
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    return value


__all__ = ["SettingError", "parse_value", "setting", "validate"]
