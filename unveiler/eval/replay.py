"""Decisions to draw in a report (the paper's Fig. 6): each evaluated method's first decision on
the first case of a few conditions, made in a simulator this module opens and closes.

The report's figures module draws what this returns (:func:`unveiler.eval.figures.write_overlays`);
``unveiler eval`` calls :func:`first_decisions` unless told ``--no-overlays``.
"""

from __future__ import annotations

from collections.abc import Sequence

from unveiler.eval.figures import DecisionSample, overlay_name
from unveiler.eval.protocol import EvalPlan
from unveiler.eval.rollouts import case_files

OVERLAY_CONDITIONS = ("6-9-partial", "9-12-full")
"""The conditions a report shows overlays of, when the evaluation has them."""


def first_decisions(plan: EvalPlan, conditions: Sequence[str] = OVERLAY_CONDITIONS) -> list[DecisionSample]:
    """For each of ``conditions`` that ``plan`` evaluates (else its first condition), the first
    case file's initial observation and every evaluated policy's decision on it, in condition
    then policy order. Builds each policy (learned ones load their weights) and one
    ``ClutterEnv``, closed before returning."""
    from unveiler.core.geometry import gripper_for
    from unveiler.sim.env import ClutterEnv

    evaluated = [c.name for c in plan.conditions]
    chosen = [c for c in conditions if c in evaluated] or evaluated[:1]
    samples = []
    env = ClutterEnv(gripper=gripper_for(plan.gripper))
    try:
        for name in chosen:
            case = case_files(plan.cases / name)[0]
            for p in plan.policies:
                policy = p.build(env)
                policy.reset()
                _, info = env.reset(options={"case": case})
                obs = info["observation"]
                samples.append(DecisionSample(overlay_name(p, name, case.stem), obs, policy.act(obs)))
    finally:
        env.close()
    return samples
