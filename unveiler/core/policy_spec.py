"""A policy by name: ``selector+executor``, each a registry name, plugin name or ``module:Class``.

:class:`PolicySpec` is the picklable description an evaluation, an experiment spec or a
DAgger collection passes to worker processes, which build it there with their own
environment (:meth:`PolicySpec.build`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from unveiler.core.options import format_component, parse_component, split_outside_brackets
from unveiler.core.policy import FactorisedPolicy
from unveiler.core.registry import make_executor, make_selector

_UNSAFE_IN_PATHS = re.compile(r'[\\/:*?"<>|\x00-\x1f]')


@dataclass(frozen=True)
class PolicySpec:
    """A selector + executor pair by name (picklable, built inside a worker).

    ``selector`` and ``executor`` are what :func:`~unveiler.core.registry.make_selector` and
    :func:`~unveiler.core.registry.make_executor` accept: a registered or plugin name, or
    ``package.module:Class``. ``fallback`` is FactorisedPolicy's: try the next most probable
    object when the executor finds no push-grasp for the chosen one. Components that declare
    ``needs_env`` (the ``oracle`` and ``noisy`` selectors) get the worker's env.
    """

    selector: str
    executor: str
    selector_config: dict[str, Any] = field(default_factory=dict)
    executor_config: dict[str, Any] = field(default_factory=dict)
    fallback: bool = True

    @property
    def label(self) -> str:
        """The canonical ``selector[options]+executor[options]`` text (:meth:`parse` reads it back)."""
        return f"{format_component(self.selector, self.selector_config)}+{format_component(self.executor, self.executor_config)}"

    @property
    def path_name(self) -> str:
        """:attr:`label` as one file or folder name on any file system: path separators, ``:``
        (a ``module:Class`` component) and the other characters Windows refuses become ``_``;
        every built-in label is unchanged."""
        return _UNSAFE_IN_PATHS.sub("_", self.label)

    @classmethod
    def parse(cls, text: str, fallback: bool = True) -> PolicySpec:
        """``selector+executor``, each optionally with constructor options in brackets:
        ``heuristic+analytic[variant=sample]``, ``sre+fcn[collision_check=false]``,
        ``mypkg.sel:MySelector[k=1]+analytic``. Values are read as true/false, integers,
        numbers, JSON lists, else strings (:mod:`unveiler.core.options`)."""
        parts = split_outside_brackets(text, "+", maxsplit=1)
        if len(parts) != 2 or not parts[0].strip() or not parts[1].strip():
            raise ValueError(f"a policy is named selector+executor, e.g. 'heuristic+analytic', got {text!r}")
        selector, selector_config = parse_component(parts[0], text)
        executor, executor_config = parse_component(parts[1], text)
        return cls(selector, executor, selector_config, executor_config, fallback=fallback)

    def build(self, env: Any = None) -> FactorisedPolicy:
        """The policy, its components built by the registry; ``env`` (a ClutterEnv) reaches the
        components that declare ``needs_env`` and is required when one does."""
        selector = make_selector(self.selector, env=env, **self.selector_config)
        executor = make_executor(self.executor, env=env, **self.executor_config)
        return FactorisedPolicy(selector, executor, fallback=self.fallback)
