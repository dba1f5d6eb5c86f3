"""Command-line flags derived from a config dataclass: one source of names, defaults and help.

Each field becomes one flag named after it (``batch_size`` -> ``--batch-size``) with the
field's default and the help text in ``field(metadata={"help": ...})``; the help shows the
default as the dataclass has it when the parser is built. Optional metadata keys: ``flag``
(another flag name, e.g. ``--episodes`` for ``episodes_per_iteration``), ``choices`` (the
allowed values of a ``str`` field; a ``Literal`` annotation gives them too) and ``metavar``.

Field types and their flags:

- ``bool``: default off -> ``--name`` turns it on; default on -> ``--no-name`` turns it off;
- ``int``, ``float``, ``str`` (also ``X | None``, default None): one value;
- ``tuple[X, X]``: that many values (``--n-objects 2 12``); ``tuple[X, ...]``: one or more;
- ``dict[str, Any]``: repeatable ``KEY=VALUE`` pairs (:func:`unveiler.core.options.parse_options`,
  the bracket body of ``name[key=value]``), merged onto the field's default;
- a nested dataclass: its own fields' flags, in a help group of their own.
"""

from __future__ import annotations

import argparse
import re
import types
import typing
from collections.abc import Collection, Mapping
from dataclasses import MISSING, Field, fields, is_dataclass
from typing import Any, Literal, TypeVar, cast

from unveiler.core.options import format_value, parse_options

T = TypeVar("T")


def _strip_optional(hint: Any) -> Any:
    """``X | None`` -> X (None stays a possible default, not a value typed on the command line)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _nested(hint: Any) -> type | None:
    """The config class of a nested-config field's type, else None."""
    return hint if isinstance(hint, type) and is_dataclass(hint) else None


def _default(f: Field[Any]) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    raise ValueError(f"field {f.name!r} has no default, so it cannot be an optional flag")


def format_default(value: Any) -> str:
    """A default as one would type it on the command line (``2 12``, ``variant=sample``, ``none``)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (tuple, list)):
        return " ".join(str(v) for v in value)
    if isinstance(value, dict):
        return ",".join(f"{k}={format_value(v)}" for k, v in value.items()) or "none"
    return str(value)


def _flag(f: Field[Any]) -> str:
    return str(f.metadata.get("flag", "--" + f.name.replace("_", "-")))


def _help(config_type: type, f: Field[Any]) -> str:
    text = f.metadata.get("help")
    if not text:
        raise ValueError(f"{config_type.__name__}.{f.name} has no help text: give it field(metadata={{'help': ...}})")
    return str(text).replace("%", "%%")  # argparse %-formats help strings


def field_help(config_type: type, name: str) -> str:
    """The help text of one field (for a command's own argument that sets it, e.g. a positional)."""
    return _help(config_type, next(f for f in fields(config_type) if f.name == name))


def add_dataclass_flags(
    parser: argparse.ArgumentParser,
    config_type: type,
    *,
    exclude: Collection[str] = (),
    defaults: Mapping[str, Any] | None = None,
) -> None:
    """Add one flag per field of ``config_type`` (module docstring) to ``parser``.

    Args:
        exclude: field names that get no flag (the command supplies them, e.g. a positional
            argument, or leaves the dataclass default); names inside nested configs count too.
        defaults: a command's own defaults for some fields (e.g. ``mdp-eval`` evaluates at
            9-12 objects), shown in its help instead of the dataclass's.
    """
    unknown = sorted((set(exclude) | set(defaults or {})) - _all_names(config_type))
    if unknown:
        raise ValueError(f"{config_type.__name__} has no field(s) {unknown}")
    _add_fields(parser, parser, config_type, set(exclude), dict(defaults or {}))


def _summary(config_type: type) -> str:
    """The first sentence of a class docstring (a help group's title)."""
    paragraph = " ".join((config_type.__doc__ or "").strip().split("\n\n")[0].split())
    return re.split(r"\.\s+(?=[A-Z])", paragraph)[0].rstrip(".")  # not at "Eq. 2"


def _add_fields(parser: argparse.ArgumentParser, container: argparse._ActionsContainer, config_type: type, exclude: set[str], defaults: dict[str, Any]) -> None:
    hints = typing.get_type_hints(config_type)
    for f in fields(config_type):
        if f.name in exclude:
            continue
        hint = _strip_optional(hints[f.name])
        nested = _nested(hint)
        if nested is not None:
            summary = _summary(nested)
            # Groups hang off the parser itself: argparse does not nest groups.
            _add_fields(parser, parser.add_argument_group(f"{nested.__name__}: {summary}" if summary else nested.__name__), nested, exclude, defaults)
            continue
        default = defaults.get(f.name, _default(f))
        help_text = _help(config_type, f)
        flag = _flag(f)
        kwargs: dict[str, Any] = {"dest": f.name, "default": default}
        if "metavar" in f.metadata:
            kwargs["metavar"] = f.metadata["metavar"]
        if hint is bool:
            switch = ("--no-" + f.name.replace("_", "-"), "store_false", "on; this flag turns it off") if default else (flag, "store_true", "off")
            container.add_argument(switch[0], action=switch[1], help=f"{help_text} (default: {switch[2]})", **kwargs)
            continue
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is dict:
            # The default's pairs come first, so that a pair given on the command line replaces its key.
            pairs = [f"{k}={format_value(v)}" for k, v in default.items()]
            kwargs.update(action="append", default=pairs, metavar=kwargs.get("metavar", "KEY=VALUE"))
            help_text += "; KEY=VALUE, repeatable"
        elif origin is tuple:
            kwargs["type"] = args[0]
            kwargs["nargs"] = "+" if len(args) == 2 and args[1] is Ellipsis else len(args)
        elif origin is Literal:
            kwargs.update(type=type(args[0]), choices=args)
        elif hint in (int, float, str):
            kwargs["type"] = hint
        else:
            raise TypeError(f"{config_type.__name__}.{f.name}: no command-line form for the type {hint!r}")
        if "choices" in f.metadata:
            kwargs["choices"] = tuple(f.metadata["choices"])
        container.add_argument(flag, help=f"{help_text} (default: {format_default(default)})", **kwargs)


def _all_names(config_type: type) -> set[str]:
    """Field names of ``config_type`` and of its nested configs."""
    hints = typing.get_type_hints(config_type)
    names = set()
    for f in fields(config_type):
        names.add(f.name)
        nested = _nested(_strip_optional(hints[f.name]))
        if nested is not None:
            names |= _all_names(nested)
    return names


def config_from_args(config_type: type[T], args: argparse.Namespace, **given: Any) -> T:
    """``config_type`` built from the parsed flags of :func:`add_dataclass_flags`.

    A field is taken from ``given`` when named there, else from ``args`` when the namespace has
    an attribute of its name (its flag, or a command's own argument of that name such as the
    ``train`` positional ``component``), else it keeps the dataclass default; nested configs
    are built the same way. Raises ValueError (the config's own validation, or a malformed
    ``KEY=VALUE``) with the message naming the field.
    """
    hints, parsed = typing.get_type_hints(config_type), vars(args)
    values: dict[str, Any] = {}
    for f in fields(cast(Any, config_type)):
        hint = _strip_optional(hints[f.name])
        nested = _nested(hint)
        if f.name in given:
            values[f.name] = given[f.name]
        elif nested is not None:
            values[f.name] = config_from_args(nested, args)
        elif f.name in parsed:
            value = parsed[f.name]
            if typing.get_origin(hint) is dict:
                flag = _flag(f)
                options: dict[str, Any] = {}
                for pair in value:
                    options.update(parse_options(pair, f"{flag} {pair}"))
                value = options
            elif typing.get_origin(hint) is tuple and value is not None:
                value = tuple(value)
            values[f.name] = value
    return config_type(**values)
