"""The target-conditioned push-grasping baseline (PPG, after Kiatos et al.; ``baselines/ppg``).

One network maps the heightmap and the target's heights to push-grasp scores over 16
rotations: the decoder of :mod:`unveiler.executors.fcn` with ``condition="target"``, trained on
the same demonstrations as the paper's decoder (``unveiler train decoder --model-opt
condition=target``). There is no object selection in front of it: run it behind the ``target``
selector (``target+ppg``), which only names the object the executor's guards look at (the
target, or what covers it); the network never sees that choice.
"""

from __future__ import annotations

import os
from typing import Any

from unveiler.core.registry import register_executor
from unveiler.executors.fcn import FCNExecutor


@register_executor("ppg")
class PPGExecutor(FCNExecutor):
    """:class:`FCNExecutor` with the target-conditioned network. ``weights`` defaults to the
    shipped target-conditioned decoder of the gripper (``fcn-ppg.safetensors`` for the compact
    one, :data:`~unveiler.executors.fcn.SHIPPED_WEIGHTS`); every other argument is the decoder's."""

    def __init__(self, weights: str | os.PathLike[str] | None = None, **kwargs: Any) -> None:
        if kwargs.get("condition", "target") != "target":
            raise ValueError(f"the ppg executor is target-conditioned; condition={kwargs['condition']!r} is the fcn executor")
        kwargs.pop("condition", None)
        super().__init__(weights=weights, condition="target", **kwargs)
