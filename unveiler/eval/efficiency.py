"""The inputs of the efficiency table (the paper's Table I): learned parameters per evaluated
method and the median decision time.

Counting parameters builds each component (:func:`count_parameters`, called by the ``eval`` and
``experiment`` commands); the report is handed the counts and only formats them
(:func:`unveiler.eval.report.write_report`), so writing a report never builds a model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.protocol import EvalResult


@dataclass(frozen=True)
class ParameterCount:
    """Learned parameters of one policy's components.

    Attributes:
        selector: the selector's (0 for a rule-based or a privileged one).
        executor: the executor's (0 for a rule-based or a privileged one).
        privileged: a component reads the simulator's ground truth (``needs_env``, e.g. the
            oracle selector): not a deployable method. Such a component is not built and counts 0.
    """

    selector: int
    executor: int
    privileged: bool = False

    @property
    def total(self) -> int:
        return self.selector + self.executor


def parameter_count(component: Any) -> int:
    """Learned parameters of a component (the elements of its ``network``'s parameters as
    trained, before any batch-norm fold for inference), 0 for a component without a ``network``."""
    # Imported here: the folding module needs torch, which a component with a network has loaded.
    from unveiler.nn.folding import trained_parameter_count

    network = getattr(component, "network", None)
    return trained_parameter_count(network) if network is not None else 0


def count_parameters(policies: Sequence[PolicySpec]) -> dict[str, ParameterCount]:
    """policy label -> its parameter count, building each component once in this process
    (learned ones load their weights). Privileged components (``needs_env``) are not built:
    they need a simulator and have nothing learned."""
    from unveiler.core.registry import make_executor, make_selector, needs_env

    counts: dict[str, ParameterCount] = {}
    for p in policies:
        selector_env, executor_env = needs_env("selector", p.selector), needs_env("executor", p.executor)
        selector = 0 if selector_env else parameter_count(make_selector(p.selector, **p.selector_config))
        executor = 0 if executor_env else parameter_count(make_executor(p.executor, **p.executor_config))
        counts[p.label] = ParameterCount(selector, executor, selector_env or executor_env)
    return counts


def efficiency_rows(result: EvalResult, parameters: Mapping[str, ParameterCount] | None) -> list[dict[str, Any]]:
    """One row per evaluated method (the ``efficiency`` list of ``results.json``): its
    parameter counts from ``parameters`` (None where a method was not counted) and the median
    selector + executor time over every recorded step, in ms (NaN without steps; measured in
    the evaluation's worker processes, one torch thread each)."""
    rows = []
    for p in result.plan.policies:
        count = (parameters or {}).get(p.label)
        totals = [s.timings.total_s for c in result.plan.conditions for r in result.records.get((p.label, c.name), []) for s in r.steps]
        rows.append(
            {
                "policy": p.label,
                "selector_parameters": count.selector if count else None,
                "executor_parameters": count.executor if count else None,
                "median_decision_ms": 1000 * float(np.median(totals)) if totals else float("nan"),
                "steps_timed": len(totals),
                "privileged": count.privileged if count else None,
            }
        )
    return rows
