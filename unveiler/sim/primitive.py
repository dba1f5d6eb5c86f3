"""The push-grasp primitive (the paper's constraints, DESIGN section 6).

Sequence for a :class:`~unveiler.core.types.PushGrasp`: the gripper appears above the start
point (higher than every object), opens to the aperture, descends to the fixed grasp height
(any contact on the way down aborts with ``COLLISION``), pushes along the angle for the push
distance with the aperture held, closes, lifts, holds, and is judged. Success needs exactly
one object lifted with the gripper and still held after the hold; otherwise ``GRASP_MISSED``
(nothing lifted), ``MULTI_OBJECT_GRASP`` (several lifted) or ``SLIPPED`` (something was between
the fingers after closing but fell during the lift or hold). A held object leaves the scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from unveiler.core.geometry import GripperSpec
from unveiler.core.types import PushGrasp
from unveiler.sim.gripper import Gripper
from unveiler.sim.world import World

APPROACH_CLEARANCE = 0.02
"""Fingertips start this far above the highest object before descending, metres."""


@dataclass(frozen=True)
class PrimitiveSpeeds:
    """Motion speeds in m/s and dwell times in physics steps (240 Hz)."""

    descend: float = 0.4
    push: float = 0.25
    lift: float = 0.4
    close_steps: int = 48
    hold_steps: int = 36
    lift_height: float = 0.15


@dataclass
class PrimitiveResult:
    """What the primitive did.

    Attributes:
        status: ``"collision"``, ``"missed"``, ``"multi"``, ``"slipped"`` or ``"grasped"``.
        grasped: the one body held at the end (``"grasped"`` only), removed from the world.
        lifted: bodies that rose with the gripper after the lift.
        moved: body -> horizontal displacement in metres of every object still in the scene
            (those that moved more than 2 mm).
        contact_bodies: bodies the gripper touched during the descent (``"collision"``).
    """

    status: str
    grasped: int | None = None
    lifted: tuple[int, ...] = ()
    moved: dict[int, float] = field(default_factory=dict)
    contact_bodies: tuple[int, ...] = ()


def execute_push_grasp(world: World, gripper: Gripper, grasp: PushGrasp, spec: GripperSpec, speeds: PrimitiveSpeeds = PrimitiveSpeeds()) -> PrimitiveResult:
    """Run one push-grasp in ``world`` with ``gripper`` (built from ``spec``) and settle the
    scene afterwards. The push runs with the palm's underside at ``spec.grasp_height +
    spec.finger_length``; a ValueError when ``gripper`` was built from another spec (the planned
    fingers would not be the simulated ones)."""
    if gripper.spec != spec:
        raise ValueError(f"the gripper in the world was built from {gripper.spec}, not from the spec the push-grasp is executed with, {spec}")
    before = world.positions()
    start_z = {b: p[2] for b, p in before.items()}
    x, y = grasp.position
    direction = np.array([math.cos(grasp.angle), math.sin(grasp.angle), 0.0])
    grasp_palm_z = spec.grasp_height + spec.finger_length
    approach_z = max(world.top_height() + APPROACH_CLEARANCE, spec.grasp_height) + spec.finger_length
    ignore = {world.table}

    gripper.teleport((x, y, approach_z), grasp.angle, grasp.aperture)
    gripper.hold(4)
    hits = gripper.move_to((x, y, grasp_palm_z), speeds.descend, abort_on_contact=True, ignore=ignore)
    if hits:
        gripper.move_to((x, y, approach_z), speeds.lift)
        gripper.go_home()
        world.settle()
        return PrimitiveResult("collision", moved=_moved(world, before), contact_bodies=tuple(sorted(hits)))

    end = np.array([x, y, grasp_palm_z]) + spec.push_distance * direction
    gripper.move_to(end, speeds.push)
    gripper.set_aperture(0.0)
    gripper.hold(speeds.close_steps)
    between = gripper.touching_finger(0) & gripper.touching_finger(1)
    between -= ignore
    gripper.move_to(end + np.array([0, 0, speeds.lift_height]), speeds.lift)
    gripper.hold(speeds.hold_steps)

    touching = gripper.touching()
    lifted = tuple(sorted(b for b in world.objects if b in touching and world.pose(b)[0][2] - start_z[b] > speeds.lift_height / 2))
    if len(lifted) == 1:
        status, grasped = "grasped", lifted[0]
        world.remove_object(grasped)
    elif len(lifted) > 1:
        status, grasped = "multi", None
    else:
        status, grasped = ("slipped" if between else "missed"), None
    gripper.set_aperture(spec.aperture_max)
    gripper.hold(12)
    gripper.go_home()
    world.settle()
    return PrimitiveResult(status, grasped=grasped, lifted=lifted, moved=_moved(world, before))


def _moved(world: World, before: dict[int, np.ndarray], threshold: float = 0.002) -> dict[int, float]:
    moved = {}
    for body, position in world.positions().items():
        shift = float(np.linalg.norm(position[:2] - before[body][:2]))
        if shift > threshold:
            moved[body] = shift
    return moved
