"""Component registries: build selectors and executors by name, by ``module:Class`` or from plugins.

One table per kind, filled three ways, all read by :func:`make_selector` / :func:`make_executor`:

- a component module registers itself with the :func:`register_selector` /
  :func:`register_executor` decorator when it is imported;
- a package declares a heavy component (torch, a simulator) with :func:`register_lazy_selector`
  / :func:`register_lazy_executor` as ``name -> "module:attribute"`` without importing it; the
  module is imported the first time the name is built. The built-in components are declared
  this way by their own packages, which ``import unveiler`` imports;
- an installed distribution names components in the entry-point groups ``unveiler.selectors``
  and ``unveiler.executors`` (``my-sel = "mypkg.sel:MySelector"`` under
  ``[project.entry-points."unveiler.selectors"]``); they are looked up by name when a name is
  not in the table, and listed by :func:`available_selectors`. A registered name wins over a
  plugin of the same name.

Anywhere a name is accepted, so is ``package.module:Class`` (any importable callable), and either
may carry options: ``mypkg.sel:MySelector[k=1]`` (:mod:`unveiler.core.options`).

A component that reads the simulator's ground truth (the ``oracle`` and ``noisy`` selectors)
declares a class (or function) attribute ``needs_env = True``; :func:`make_selector` and
:func:`make_executor` read it, here and nowhere else, and pass their ``env`` argument only to such
components. Heavy optional dependencies are imported inside a component, never here.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
from collections.abc import Callable
from typing import Any, Literal, TypeVar, cast

from unveiler.core.options import parse_component
from unveiler.core.protocols import Executor, Selector

Factory = Callable[..., Any]
F = TypeVar("F", bound=Factory)
Kind = Literal["selector", "executor"]

KINDS: tuple[Kind, ...] = ("selector", "executor")
ENTRY_POINT_GROUPS: dict[Kind, str] = {"selector": "unveiler.selectors", "executor": "unveiler.executors"}
"""The entry-point group (distribution metadata, not a module) in which plugins of each kind are named."""

_METHOD: dict[Kind, str] = {"selector": "select", "executor": "plan"}
_RESERVED = frozenset(":[]+,= \t\n")
"""Characters of the component-spec syntax, which a registered name may not contain."""

_TABLES: dict[Kind, dict[str, Factory | str]] = {"selector": {}, "executor": {}}
"""kind -> name -> factory, or ``"module:attribute"`` for a lazy entry not loaded yet. The one
process-wide table a registry needs: filled at import time by the components themselves."""


class UnknownComponentError(KeyError):
    """No component of that kind is registered under the name; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly.
        return str(self.args[0])


class EnvironmentRequiredError(TypeError):
    """A component that reads the simulator (``needs_env``) was built without ``env=``."""


def _check_name(kind: Kind, name: object) -> str:
    if not isinstance(name, str) or not name:
        raise ValueError(f"a {kind} name must be a non-empty string, got {name!r}")
    bad = sorted(set(name) & _RESERVED)
    if bad:
        raise ValueError(f"{kind} name {name!r} contains {bad}: ':' marks a module:Class spec and brackets, '+', ',' and '=' belong to options")
    return name


def _qualified(factory: Factory) -> str:
    return f"{getattr(factory, '__module__', '?')}:{getattr(factory, '__qualname__', repr(factory))}"


def _register(kind: Kind, name: str) -> Callable[[F], F]:
    table = _TABLES[kind]
    _check_name(kind, name)

    def decorator(factory: F) -> F:
        existing = table.get(name)
        # A lazy entry is filled in by the module it names registering the same object.
        if isinstance(existing, str) and existing != _qualified(factory):
            raise ValueError(f"{kind} {name!r} is already declared as {existing}, not {_qualified(factory)}")
        if existing is not None and not isinstance(existing, str) and existing is not factory:
            raise ValueError(f"{kind} {name!r} is already registered to {_qualified(existing)}")
        table[name] = factory
        return factory

    return decorator


def _register_lazy(kind: Kind, name: str, target: str) -> None:
    table = _TABLES[kind]
    _check_name(kind, name)
    module, sep, attribute = target.partition(":")
    if not sep or not module or not attribute:
        raise ValueError(f"a lazy {kind} entry names 'package.module:attribute', got {target!r} for {name!r}")
    existing = table.get(name)
    if existing is None:
        table[name] = target
    elif (existing if isinstance(existing, str) else _qualified(existing)) != target:
        shown = existing if isinstance(existing, str) else _qualified(existing)
        raise ValueError(f"{kind} {name!r} is already registered to {shown}, not {target}")


def register_selector(name: str) -> Callable[[F], F]:
    """Class or function decorator: make ``make_selector(name, **cfg)`` call it with ``cfg``."""
    return _register("selector", name)


def register_executor(name: str) -> Callable[[F], F]:
    """Class or function decorator: make ``make_executor(name, **cfg)`` call it with ``cfg``."""
    return _register("executor", name)


def register_lazy_selector(name: str, target: str) -> None:
    """Declare selector ``name`` as ``"package.module:attribute"``, imported when first built."""
    _register_lazy("selector", name, target)


def register_lazy_executor(name: str, target: str) -> None:
    """Declare executor ``name`` as ``"package.module:attribute"``, imported when first built."""
    _register_lazy("executor", name, target)


def _import_target(kind: Kind, spec: str, target: str, missing_is_unknown: bool) -> Factory:
    """The callable ``target`` (``module:attribute``, the attribute may be dotted) names.

    ``missing_is_unknown``: a module or attribute that does not exist is an
    :class:`UnknownComponentError` (a user's ``module:Class`` spec), else an ImportError."""
    module_name, _, attribute = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        # Only the named module (or a package above it) missing means a wrong name; a module
        # that exists but fails inside on a missing dependency keeps its own error.
        if not missing_is_unknown or exc.name is None or not (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise
        raise UnknownComponentError(f"{kind} {spec!r}: no module {module_name!r} to import (is it installed, or on sys.path?)") from None
    for part in attribute.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            message = f"{kind} {spec!r}: module {module_name!r} has no attribute {attribute!r}"
            if missing_is_unknown:
                raise UnknownComponentError(message) from None
            raise ImportError(message) from None
    if not callable(obj):
        raise TypeError(f"{kind} {spec!r}: {target} is a {type(obj).__name__}, not a class or function")
    return cast(Factory, obj)


def _plugins(kind: Kind) -> dict[str, list[importlib.metadata.EntryPoint]]:
    """Entry points of the kind's group by name (a list: two distributions may claim one name)."""
    found: dict[str, list[importlib.metadata.EntryPoint]] = {}
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUPS[kind]):
        found.setdefault(entry.name, []).append(entry)
    return found


def _entry_origin(entry: importlib.metadata.EntryPoint) -> str:
    dist = getattr(entry, "dist", None)
    return f"{entry.value} (distribution {dist.name if dist is not None else '?'})"


def _resolve(kind: Kind, name: str) -> Factory:
    """The factory a bare name or a ``module:attribute`` spec (without options) names."""
    if ":" in name:
        return _import_target(kind, name, name, missing_is_unknown=True)
    table = _TABLES[kind]
    entry = table.get(name)
    if isinstance(entry, str):
        factory = _import_target(kind, name, entry, missing_is_unknown=False)
        table[name] = factory  # loaded once; the module's own decorator may have done this already
        return factory
    if entry is not None:
        return entry
    claims = _plugins(kind).get(name, [])
    if len(claims) > 1:
        raise ValueError(f"{kind} {name!r} is claimed by several installed plugins: {', '.join(_entry_origin(e) for e in claims)}")
    if claims:
        try:
            loaded = claims[0].load()
        except (ImportError, AttributeError) as exc:
            raise ImportError(f"{kind} {name!r}: the plugin entry point {_entry_origin(claims[0])} failed to load: {exc}") from exc
        if not callable(loaded):
            raise TypeError(f"{kind} {name!r}: the plugin entry point {_entry_origin(claims[0])} is a {type(loaded).__name__}, not a class or function")
        return cast(Factory, loaded)
    known = ", ".join(_available(kind)) or "(none)"
    raise UnknownComponentError(f"unknown {kind} {name!r}; known {kind}s: {known} (or name one as package.module:Class)")


def _factory_needs_env(kind: Kind, name: str, factory: Factory) -> bool:
    """The component's ``needs_env`` declaration: the one place it is read."""
    flag = getattr(factory, "needs_env", False)
    if not isinstance(flag, bool):
        raise TypeError(f"{kind} {name!r}: needs_env must be True or False, got {flag!r}")
    return flag


def declared_secret_options(kind: Kind, name: str) -> tuple[str, ...]:
    """The option names component ``name`` (no options) declares secret, its class or function
    attribute ``secret_options`` (e.g. ``("api_key",)``), read here and nowhere else; labels,
    paths, records and reports redact them (:func:`unveiler.core.options.redact_options`), on
    top of the names that mark a secret by themselves (``api_key``, ``*_token``, ...).

    Imports the component's module; a name that does not resolve declares nothing (building it
    raises the registry's own error)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    try:
        factory = _resolve(kind, name)
    except Exception:  # noqa: BLE001 - an unknown or broken component is reported when it is built
        return ()
    declared = getattr(factory, "secret_options", ())
    if isinstance(declared, str) or not isinstance(declared, (tuple, list, frozenset, set)) or not all(isinstance(d, str) for d in declared):
        raise TypeError(f"{kind} {name!r}: secret_options must be a tuple of option names, got {declared!r}")
    return tuple(declared)


def needs_env(kind: Kind, spec: str) -> bool:
    """Whether the component ``spec`` names (options allowed) is built with the environment.

    Imports the component's module (a lazy or plugin one too)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    name, _ = parse_component(spec)
    return _factory_needs_env(kind, name, _resolve(kind, name))


def _bind(kind: Kind, spec: str, env: Any, config: dict[str, Any]) -> tuple[str, Factory, dict[str, Any]]:
    """The component's name, factory and complete keyword arguments (env included where it is
    needed), checked against the factory's signature; nothing is built."""
    name, options = parse_component(spec)
    for key in options:
        if key == "env":
            raise ValueError(f"{kind} {spec!r}: the environment is passed as make_{kind}(..., env=env), not as an option")
        if key in config:
            raise ValueError(f"{kind} option {key!r} is given both in {spec!r} and as a keyword argument")
    config = {**options, **config}
    factory = _resolve(kind, name)
    if _factory_needs_env(kind, name, factory):
        if env is None:
            raise EnvironmentRequiredError(
                f"{kind} {name!r} reads the simulator's ground truth (needs_env): build it with make_{kind}({name!r}, env=env), env a ClutterEnv"
            )
        config = {"env": env, **config}
    try:
        inspect.signature(factory).bind(**config)
    except TypeError as exc:
        params = [p for p in inspect.signature(factory).parameters if p != "self"]
        hint = " (a component that takes the environment declares needs_env = True)" if "env" in params and "env" not in config else ""
        raise TypeError(f"{kind} {name!r}: bad configuration {sorted(config)} ({exc}); it accepts {params}{hint}") from None
    return name, factory, config


def _make(kind: Kind, spec: str, env: Any, config: dict[str, Any]) -> Any:
    name, factory, config = _bind(kind, spec, env, config)
    component = factory(**config)
    if not callable(getattr(component, _METHOD[kind], None)):
        raise TypeError(f"{kind} {name!r}: {_qualified(factory)} built a {type(component).__name__}, which has no {_METHOD[kind]}() method")
    return component


def check_component(kind: Kind, spec: str, /, **config: Any) -> None:
    """Raise what :func:`make_selector` / :func:`make_executor` would for an unknown name, a
    plugin that fails to import or options the component does not take, without building it
    (no weights are loaded, no environment is needed): an evaluation checks every policy this
    way before it runs a single episode."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    _bind(kind, spec, _NOT_BUILT, config)


_NOT_BUILT = object()
"""The env a checked component would get: it is only bound to the signature, never passed."""


def make_selector(spec: str, /, env: Any = None, **config: Any) -> Selector:
    """A selector by registry name, plugin name or ``package.module:Class``, options in brackets
    or as keywords: ``make_selector("heuristic", temperature=0.25)``,
    ``make_selector("mypkg.sel:MySelector[k=1]")``. ``env`` (a ClutterEnv) reaches only the
    selectors that declare ``needs_env`` (``make_selector("oracle", env=env)``); it is required
    for them and ignored by the others."""
    return cast(Selector, _make("selector", spec, env, config))


def make_executor(spec: str, /, env: Any = None, **config: Any) -> Executor:
    """An executor by registry name, plugin name or ``package.module:Class``, e.g.
    ``make_executor("analytic", variant="clearance")`` or ``make_executor("analytic[variant=clearance]")``;
    ``env`` as in :func:`make_selector`."""
    return cast(Executor, _make("executor", spec, env, config))


def _available(kind: Kind) -> list[str]:
    return sorted(set(_TABLES[kind]) | set(_plugins(kind)))


def available_selectors() -> list[str]:
    """Sorted names ``make_selector`` accepts: registered, declared and installed plugins."""
    return _available("selector")


def available_executors() -> list[str]:
    """Sorted names ``make_executor`` accepts: registered, declared and installed plugins."""
    return _available("executor")
