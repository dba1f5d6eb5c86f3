"""One syntax for naming a component with options, used everywhere a user names one.

``name`` or ``name[key=value,key=value]``: policy labels (``sre+fcn[collision_check=false]``),
``unveiler eval --selector``, experiment specs, model and segmenter options on the command
line (``--model-opt binary_masks=true`` is the bracket body without the brackets). Values read
as ``true`` / ``false`` (any case), integers, floats, JSON lists (``channels=[8,16,32]``), else
as text. :func:`format_component` writes the canonical form (keys sorted) that
:func:`parse_component` reads back unchanged, so a label can be parsed again.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from typing import Any

from unveiler.core.validation import OptionError


def parse_value(text: str) -> Any:
    """An option value: bool, int, float, a JSON list, else the text itself (stripped)."""
    text = text.strip()
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text.startswith("["):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            raise OptionError(f"option value {text!r} starts like a list but is not one (write it as JSON, e.g. [8,16,32])") from None
    return text


def split_outside_brackets(text: str, separator: str, maxsplit: int = -1) -> list[str]:
    """``text`` split at each ``separator`` outside brackets, at most ``maxsplit`` times (-1: no
    limit): an option's list value keeps its commas, a policy's options keep a ``+``."""
    parts: list[str] = []
    depth = start = 0
    for i, char in enumerate(text):
        if char == "[":
            depth += 1
        elif char == "]":
            depth -= 1
        elif char == separator and depth == 0 and (maxsplit < 0 or len(parts) < maxsplit):
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


def parse_options(body: str, where: str | None = None) -> dict[str, Any]:
    """``key=value,key=value`` -> {key: value}; ``where`` names the text in error messages."""
    options: dict[str, Any] = {}
    for item in filter(str.strip, split_outside_brackets(body, ",")):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise OptionError(f"option {item.strip()!r} in {where or body!r} is not key=value")
        if key in options:
            raise OptionError(f"option {key!r} is given twice in {where or body!r}")
        options[key] = parse_value(value)
    return options


def parse_component(text: str, where: str | None = None) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name[key=value,...]`` -> (name, options). ``where`` (the whole text the
    component came from, e.g. a policy label) names it in error messages."""
    where = where or text
    name, bracket, rest = text.strip().partition("[")
    name = name.strip()
    if not name:
        raise OptionError(f"a component needs a name before its options, e.g. 'heuristic[temperature=0.25]', got {where!r}")
    if not bracket:
        return name, {}
    if not rest.endswith("]"):
        raise OptionError(f"component options go in brackets after the name, e.g. 'sre+fcn[collision_check=false]', got {where!r}")
    return name, parse_options(rest[:-1], where)


def format_value(value: Any) -> str:
    """The text :func:`parse_value` reads back as ``value``."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return json.dumps(list(value), separators=(",", ":"))
    return str(value)


def format_component(name: str, options: dict[str, Any]) -> str:
    """``name[key=value,...]`` with the keys sorted (just ``name`` without options)."""
    if not options:
        return name
    return name + "[" + ",".join(f"{k}={format_value(v)}" for k, v in sorted(options.items())) + "]"


REDACTED = "***"
"""What a secret option's value is written as in every label, path, record, report and log line."""

_SHORTEST_MASKED_PREFIX = 8  # characters: a secret's prefix this long or longer is masked too
_SECRET_NAME = re.compile(r"^(api_key|.*_key|.*_token|.*secret|.*password)$", re.IGNORECASE)
_SECRET_ASSIGNMENT = re.compile(
    r"(?i)(?<![A-Za-z0-9_])((?:api_key|[A-Za-z0-9_]*_key|[A-Za-z0-9_]*_token|[A-Za-z0-9_]*secret|[A-Za-z0-9_]*password)=)([^,\]\s'\"]+)"
)


def is_secret_option(name: str, declared: Iterable[str] = ()) -> bool:
    """Whether option ``name`` holds a secret: ``api_key``, a name ending in ``_key`` or
    ``_token``, or in ``secret`` / ``password`` (any case), or one the component declares
    (its ``secret_options``, :func:`unveiler.core.registry.declared_secret_options`)."""
    return name in set(declared) or bool(_SECRET_NAME.match(name))


def redact_options(options: Mapping[str, Any], declared: Iterable[str] = ()) -> dict[str, Any]:
    """``options`` with the value of every secret option (:func:`is_secret_option`) replaced by
    :data:`REDACTED`; an option set to None (no secret given) is kept as it is."""
    declared = tuple(declared)
    return {k: (REDACTED if v is not None and is_secret_option(k, declared) else v) for k, v in options.items()}


def secret_values(options: Mapping[str, Any], declared: Iterable[str] = ()) -> list[str]:
    """The text of every secret option's value in ``options`` (what :func:`mask_secrets` masks)."""
    declared = tuple(declared)
    return [format_value(v) for k, v in options.items() if v is not None and is_secret_option(k, declared) and format_value(v)]


def mask_secrets(text: str, secrets: Iterable[str] = ()) -> str:
    """``text`` with every occurrence of each of ``secrets`` replaced by :data:`REDACTED`, and
    the value of every ``name=value`` whose name marks a secret (``api_key=...``) too, and any
    first 8 or more characters of a secret (text cut to a length may end inside one): what a
    command line, a log line or a stored reply goes through before it is written."""
    for secret in sorted({s for s in secrets if s}, key=len, reverse=True):
        text = text.replace(secret, REDACTED)
        # A reply cut to a length for a record may end inside a secret: its first characters go too.
        for length in range(len(secret) - 1, min(_SHORTEST_MASKED_PREFIX, len(secret)) - 1, -1):
            text = text.replace(secret[:length], REDACTED)
    return _SECRET_ASSIGNMENT.sub(lambda m: m.group(1) + REDACTED, text)
