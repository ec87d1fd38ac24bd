"""Type checks of user settings against their annotations, shared by every config of the package.

Pure Python: the frequency configs, the cache config and the strategies' own arguments all check
their values here, so that one kind of wrong value gets one kind of message wherever it is given.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Literal


def check_type(name: str, value: object, expected: object) -> object:
    """``value`` if it has the annotated type ``expected`` (bool, int, float, str, a Literal of strings,
    or a union of them with None; an int given for a float becomes a float; numbers must be
    finite), else a ValueError that begins with ``name``."""
    options = typing.get_args(expected) if isinstance(expected, types.UnionType) else (expected,)
    for option in options:
        if option is type(None) and value is None:
            return value
        if typing.get_origin(option) is Literal and isinstance(value, str) and value in typing.get_args(option):
            return value
        if option is bool and isinstance(value, bool):
            return value
        if option is str and isinstance(value, str):
            return value
        if option is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if option is float and isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
    raise ValueError(f"{name} must be {_describe(options)}, got {value!r}")


def check_fields(config: object, label: str) -> None:
    """Check every field of the dataclass ``config`` against its annotation (:func:`check_type`,
    errors beginning ``"{label} {field}"``), storing the checked value (an int given for a float
    becomes a float); for a frozen dataclass's ``__post_init__``."""
    hints = typing.get_type_hints(type(config))
    for field in dataclasses.fields(config):
        value = check_type(f"{label} {field.name}", getattr(config, field.name), hints[field.name])
        object.__setattr__(config, field.name, value)


def _describe(options: tuple[object, ...]) -> str:
    words = []
    for option in options:
        if typing.get_origin(option) is Literal:
            words.append("one of " + ", ".join(repr(v) for v in typing.get_args(option)))
        elif option is type(None):
            words.append("null")
        else:
            words.append(
                {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}.get(
                    option, str(option)
                )
            )
    return " or ".join(words)
