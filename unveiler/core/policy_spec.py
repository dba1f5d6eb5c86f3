"""A policy by name: ``selector+executor``, each a registry name, plugin name or ``module:Class``.

:class:`PolicySpec` is the picklable description an evaluation, an experiment spec or a
DAgger collection passes to worker processes, which build it there with their own
environment (:meth:`PolicySpec.build`).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from unveiler.core.options import format_component, parse_component, redact_options, secret_values, split_outside_brackets
from unveiler.core.policy import DECISIONS, FactorisedPolicy
from unveiler.core.registry import declared_secret_options, make_executor, make_selector

_PLAIN_PATH_NAME = re.compile(r"[A-Za-z0-9_+=,.\[\]-]{1,160}")
"""A label that is one file name on any file system as it is (its path name is the label itself)."""
_NOT_PLAIN = re.compile(r"[^A-Za-z0-9_+=,.\[\]-]+")
_DECISION_OPTIONS = ("top_k", "selector_weight", "objective", "obstacle_value")
"""Options of the joint decision (:class:`~unveiler.core.policy.FactorisedPolicy`)."""
DEFAULT_PLANNERS = {
    "compact": "sre+fcn[aperture_margin=0.008,start_offset=0.005,weights=fcn-compact-outcomes-r2.safetensors]+joint[objective=progress,obstacle_value=0.5,top_k=1]",
    "household": "sre+fcn+joint[objective=progress,obstacle_value=0.5,top_k=1]",
}
"""The default planner for each gripper preset (what :class:`~unveiler.planner.RGBDPlanner`
builds when it is given no selector or executor): the shipped SRE in front of the outcome
decoder for that gripper, deciding on the expected progress toward the target between the
SRE's pick and the visible target (:mod:`unveiler.core.policy`). The compact decoder's
push-grasps are taken 5 mm further along their push and 8 mm wider than it predicts them
(``FCNExecutor(start_offset=, aperture_margin=)``); the household decoder's are not, since the
same move lost completion at full occlusion on the household tuning cases. Chosen on tuning
cases and measured on the shipped cases in ``reports/execution-aware/README.md``. Policy labels
name what they run, so ``sre+fcn`` stays the sequential pair with the imitation decoder."""
_SLUG_LENGTH = 100  # characters of the slug before the hash: far below the 255-byte name limit
_HASH_LENGTH = 12  # hex digits of sha256(label) after the slug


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
    decision: str = "sequential"
    decision_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.decision not in DECISIONS:
            raise ValueError(f"a policy's decision must be one of {DECISIONS}, got {self.decision!r}")
        if self.decision == "sequential" and self.decision_config:
            raise ValueError(f"the sequential decision takes no options, got {sorted(self.decision_config)}")
        unknown = sorted(set(self.decision_config) - set(_DECISION_OPTIONS))
        if unknown:
            raise ValueError(f"unknown decision option(s) {unknown}; known: {sorted(_DECISION_OPTIONS)}")

    @cached_property
    def label(self) -> str:
        """The canonical ``selector[options]+executor[options]`` text, secrets redacted: the
        value of every secret option (``api_key``, ``*_key``, ``*_token``, ``*secret``,
        ``*password``, and what a component declares in ``secret_options``) is written ``***``.
        This is the name of the policy in every record, report, figure and log line; without
        secrets :meth:`parse` reads it back to an equal spec. The real values are only in
        ``selector_config`` / ``executor_config``, which reach the components. Computed once
        per spec (finding a component's declared secrets may import its module)."""
        label = f"{self._component_label('selector')}+{self._component_label('executor')}"
        if self.decision != "sequential":
            label += "+" + format_component(self.decision, self.decision_config)
        return label

    def _component_label(self, kind: str) -> str:
        name, options = (self.selector, self.selector_config) if kind == "selector" else (self.executor, self.executor_config)
        declared = declared_secret_options("selector" if kind == "selector" else "executor", name) if options else ()
        return format_component(name, redact_options(options, declared))

    def secrets(self) -> list[str]:
        """The values of the spec's secret options (see :attr:`label`), for masking them in text
        a component returns (:func:`unveiler.core.options.mask_secrets`)."""
        found: list[str] = []
        for kind, name, options in (("selector", self.selector, self.selector_config), ("executor", self.executor, self.executor_config)):
            if options:
                found += secret_values(options, declared_secret_options("selector" if kind == "selector" else "executor", name))
        return found

    @property
    def path_name(self) -> str:
        """:attr:`label` as one safe, stable file or folder name on any file system.

        A plain label (letters, digits and ``_+=,.[]-``, not starting with ``.`` or ``-``, at
        most 160 characters: every built-in policy) is its own path name. Any other label
        becomes a slug, each run of other characters (``/``, ``:``, spaces, ...) one ``_``, cut
        to 100 characters, then ``-`` and the first 12 hex digits of the sha256 of the label:
        two labels that differ only where the slug replaced characters get different names,
        and no name holds a path separator or starts a hidden or relative name. Secrets are
        redacted before (the label is the redacted one)."""
        label = self.label
        if _PLAIN_PATH_NAME.fullmatch(label) and label[0] not in ".-":
            return label
        slug = _NOT_PLAIN.sub("_", label)[:_SLUG_LENGTH].lstrip(".-") or "policy"
        return f"{slug}-{hashlib.sha256(label.encode('utf-8')).hexdigest()[:_HASH_LENGTH]}"

    @classmethod
    def parse(cls, text: str, fallback: bool = True) -> PolicySpec:
        """``selector+executor``, each optionally with constructor options in brackets:
        ``heuristic+analytic[variant=sample]``, ``sre+fcn[collision_check=false]``,
        ``mypkg.sel:MySelector[k=1]+analytic``; a third part names the decision,
        ``sre+fcn+joint[top_k=3]`` (:mod:`unveiler.core.policy`; absent: ``sequential``). Values are read as true/false, integers,
        numbers, JSON lists, else strings (:mod:`unveiler.core.options`)."""
        parts = split_outside_brackets(text, "+")
        if len(parts) not in (2, 3) or not all(part.strip() for part in parts):
            raise ValueError(
                f"a policy is named selector+executor or selector+executor+decision, e.g. 'heuristic+analytic' or 'sre+fcn+joint[top_k=3]', got {text!r}"
            )
        selector, selector_config = parse_component(parts[0], text)
        executor, executor_config = parse_component(parts[1], text)
        decision, decision_config = parse_component(parts[2], text) if len(parts) == 3 else ("sequential", {})
        return cls(selector, executor, selector_config, executor_config, fallback=fallback, decision=decision, decision_config=decision_config)

    def build(self, env: Any = None, **executor_config: Any) -> FactorisedPolicy:
        """The policy, its components built by the registry; ``env`` (a ClutterEnv) reaches the
        components that declare ``needs_env`` and is required when one does. An executor whose
        constructor takes a ``gripper`` plans for the env's (``env.gripper_spec``, the simulated
        hand) unless the spec's options set one. ``executor_config`` adds executor options that
        a label cannot spell (a :class:`~unveiler.core.geometry.GripperSpec`) or overrides the
        spec's."""
        from unveiler.core.geometry import GripperSpec
        from unveiler.core.registry import check_component

        selector = make_selector(self.selector, env=env, **self.selector_config)
        executor_config = {**self.executor_config, **executor_config}
        gripper = getattr(env, "gripper_spec", None)
        if isinstance(gripper, GripperSpec) and "gripper" not in executor_config:
            try:  # binds the options to the constructor's signature; builds nothing
                check_component("executor", self.executor, **executor_config, gripper=gripper)
            except TypeError:
                pass  # it takes no gripper (or not these options: make_executor says which)
            else:
                executor_config["gripper"] = gripper
        executor = make_executor(self.executor, env=env, **executor_config)
        return FactorisedPolicy(selector, executor, fallback=self.fallback, decide=self.decision, **self.decision_config)


def default_planner(gripper: Any = None) -> str:
    """The label of the default planner (:data:`DEFAULT_PLANNERS`) for ``gripper`` (a
    :class:`~unveiler.core.geometry.GripperSpec`; None or any spec other than the household
    preset: the compact one's)."""
    from unveiler.core.geometry import GRIPPERS

    return DEFAULT_PLANNERS["household" if gripper == GRIPPERS["household"] else "compact"]
