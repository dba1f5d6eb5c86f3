"""Checks for component options: one line each, errors that name the option and what it takes.

Options reach a component from a policy label (``heuristic[temperature=hot]``), an experiment
spec or Python; :func:`unveiler.core.options.parse_value` reads numbers, booleans and lists and
leaves anything else as text. Each check returns the value in its canonical type (a float, an
int, a bool) or raises :class:`OptionError` (a ``ValueError``) such as
``temperature must be a positive number, got 'hot' (str)``, instead of the comparison
``TypeError`` a bare ``temperature > 0`` would give.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Collection
from typing import Any

__all__ = [
    "OptionError",
    "boolean",
    "integer",
    "non_negative_number",
    "one_of",
    "optional_path",
    "positive_number",
    "real_number",
]


class OptionError(ValueError):
    """A component option has the wrong type or value; the message names the option."""


def _shown(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def real_number(name: str, value: Any, minimum: float | None = None, strict: bool = False, maximum: float | None = None) -> float:
    """``value`` as a finite float, at least ``minimum`` (greater than it when ``strict``) and
    at most ``maximum``; booleans and text are not numbers."""
    bound = ""
    if minimum is not None:
        bound = f" {'>' if strict else '>='} {minimum:g}"
    if maximum is not None:
        bound += f"{' and' if bound else ''} <= {maximum:g}"
    expected = f"a finite number{bound}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise OptionError(f"{name} must be {expected}, got {_shown(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise OptionError(f"{name} must be {expected}, got {number}")
    if minimum is not None and (number <= minimum if strict else number < minimum):
        raise OptionError(f"{name} must be {expected}, got {number:g}")
    if maximum is not None and number > maximum:
        raise OptionError(f"{name} must be {expected}, got {number:g}")
    return number


def positive_number(name: str, value: Any) -> float:
    """``value`` as a finite float > 0 (a temperature, a timeout in seconds)."""
    return real_number(name, value, minimum=0.0, strict=True)


def non_negative_number(name: str, value: Any) -> float:
    """``value`` as a finite float >= 0 (a margin in metres, a backoff in seconds)."""
    return real_number(name, value, minimum=0.0)


def integer(name: str, value: Any, minimum: int | None = None) -> int:
    """``value`` as an int (an integral float such as 3.0 is not one), at least ``minimum``."""
    expected = "an integer" + (f" >= {minimum}" if minimum is not None else "")
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise OptionError(f"{name} must be {expected}, got {_shown(value)}")
    number = int(value)
    if minimum is not None and number < minimum:
        raise OptionError(f"{name} must be {expected}, got {number}")
    return number


def boolean(name: str, value: Any) -> bool:
    """``value`` when it is a bool (``true`` / ``false`` in a label); text such as "no" is not."""
    if not isinstance(value, bool):
        raise OptionError(f"{name} must be true or false, got {_shown(value)}")
    return value


def one_of(name: str, value: Any, choices: Collection[str]) -> str:
    """``value`` when it is one of the strings ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise OptionError(f"{name} must be one of {sorted(choices)}, got {_shown(value)}")
    return value


def optional_path(name: str, value: Any) -> str | os.PathLike[str] | None:
    """``value`` when it is None, a non-empty string or an ``os.PathLike`` (a file name)."""
    if value is None or isinstance(value, os.PathLike):
        return value
    if isinstance(value, str) and value.strip():
        return value
    raise OptionError(f"{name} must be a file path (text), got {_shown(value)}")
