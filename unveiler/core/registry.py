"""Component registries: build selectors and executors by name.

Components register themselves with :func:`register_selector` / :func:`register_executor`
when their module is imported; :func:`make_selector` imports the built-in component packages
first, so a name works without the caller importing anything. Heavy optional dependencies are
imported inside a component's constructor, not here.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Callable, TypeVar

from unveiler.core.protocols import Executor, Selector

Factory = Callable[..., Any]
F = TypeVar("F", bound=Factory)

_SELECTORS: dict[str, Factory] = {}
_EXECUTORS: dict[str, Factory] = {}
_BUILTIN_PACKAGES = ("unveiler.selectors", "unveiler.executors")
_LAZY = {
    "selector": {
        "oracle": "unveiler.sim.oracle_selector:OracleSelector",
        "noisy": "unveiler.sim.noisy_selector:NoisySelector",
        "sre": "unveiler.selectors.sre:SRESelector",
    },
    "executor": {"fcn": "unveiler.executors.fcn:FCNExecutor", "ppg": "unveiler.executors.ppg:PPGExecutor"},
}
"""Components that import heavy packages (the simulator, torch): loaded only when asked for by name."""


class UnknownComponentError(KeyError):
    """No component of that kind is registered under the name; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly.
        return str(self.args[0])


def _load_builtins() -> None:
    for package in _BUILTIN_PACKAGES:
        importlib.import_module(package)


def _register(table: dict[str, Factory], kind: str, name: str) -> Callable[[F], F]:
    if not name or not isinstance(name, str):
        raise ValueError(f"a {kind} name must be a non-empty string, got {name!r}")

    def decorator(factory: F) -> F:
        existing = table.get(name)
        if existing is not None and existing is not factory:
            raise ValueError(f"{kind} {name!r} is already registered to {existing.__module__}.{existing.__qualname__}")
        table[name] = factory
        return factory

    return decorator


def register_selector(name: str) -> Callable[[F], F]:
    """Class or function decorator: make ``make_selector(name, **cfg)`` call it with ``cfg``."""
    return _register(_SELECTORS, "selector", name)


def register_executor(name: str) -> Callable[[F], F]:
    """Class or function decorator: make ``make_executor(name, **cfg)`` call it with ``cfg``."""
    return _register(_EXECUTORS, "executor", name)


def _make(table: dict[str, Factory], kind: str, name: str, config: dict[str, Any]) -> Any:
    _load_builtins()
    if name in _LAZY[kind] and name not in table:
        module, _, attribute = _LAZY[kind][name].partition(":")
        table[name] = getattr(importlib.import_module(module), attribute)
    try:
        factory = table[name]
    except (KeyError, TypeError):
        known = ", ".join(sorted(set(table) | set(_LAZY[kind]))) or "(none)"
        raise UnknownComponentError(f"unknown {kind} {name!r}; known {kind}s: {known}") from None
    try:
        inspect.signature(factory).bind(**config)
    except TypeError as exc:
        params = [p for p in inspect.signature(factory).parameters if p != "self"]
        raise TypeError(f"{kind} {name!r}: bad configuration {sorted(config)} ({exc}); it accepts {params}") from None
    return factory(**config)


def make_selector(name: str, **config: Any) -> Selector:
    """A selector by registry name, e.g. ``make_selector("heuristic", temperature=0.25)``."""
    return _make(_SELECTORS, "selector", name, config)


def make_executor(name: str, **config: Any) -> Executor:
    """An executor by registry name, e.g. ``make_executor("analytic", variant="clearance")``."""
    return _make(_EXECUTORS, "executor", name, config)


def available_selectors() -> list[str]:
    """Sorted names ``make_selector`` accepts."""
    _load_builtins()
    return sorted(set(_SELECTORS) | set(_LAZY["selector"]))


def available_executors() -> list[str]:
    """Sorted names ``make_executor`` accepts."""
    _load_builtins()
    return sorted(set(_EXECUTORS) | set(_LAZY["executor"]))
