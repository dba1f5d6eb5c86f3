"""The PyBullet simulation: the only package that imports pybullet.

Importing it registers the gymnasium environment ``unveiler/ClutterRetrieval-v0``
(``gymnasium.make("unveiler/ClutterRetrieval-v0", scene=SceneSpec(...))``; or, without
importing first, ``gymnasium.make("unveiler.sim:unveiler/ClutterRetrieval-v0")``).
"""

import gymnasium

from unveiler.sim.native_output import silenced_native_output

with silenced_native_output():
    import pybullet  # noqa: F401 - imported here first, where its build-time banner is silenced

from unveiler.sim.env import ClutterEnv
from unveiler.sim.objects import ObjectModel, ObjectSet, ObjectSetError
from unveiler.sim.observe import MaskDegradation
from unveiler.sim.oracle import Oracle, OracleLabels
from unveiler.sim.scenes import SceneCase, SceneError, SceneSpec, generate_scene
from unveiler.sim.world import World

ENV_ID = "unveiler/ClutterRetrieval-v0"
if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="unveiler.sim.env:ClutterEnv")

__all__ = [
    "ENV_ID",
    "ClutterEnv",
    "MaskDegradation",
    "ObjectModel",
    "ObjectSet",
    "ObjectSetError",
    "Oracle",
    "OracleLabels",
    "SceneCase",
    "SceneError",
    "SceneSpec",
    "World",
    "generate_scene",
]
