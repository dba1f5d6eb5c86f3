"""The privileged oracle (DESIGN section 7): which removals are acceptable next, from ground truth.

Definitions, for an object i in the current world:

- **rests on**: i rests on j when they touch with a contact normal within 60 degrees of
  vertical and i is the upper one (PyBullet's contact normal on j points from j to i).
- **free**: nothing rests on i.
- **grasp fit** at angle k (the 16 bins): two finger boxes (finger width x thickness x length,
  fingertips at the grasp height) placed on either side of i's extent across the closing
  axis, with the aperture that extent plus 5 mm a side, within the gripper's limits. The fit
  is collision-checked with python-fcl against the convex hulls of the other objects, and so
  is the gap between the fingers (a neighbour there would be lifted too: a multi-object
  grasp); the objects hit form the blocking set C_k(i). A k whose aperture would exceed the limit is
  not a fit.
- **graspable**: free, and some k has an empty C_k(i).
- **blockers** B(i) of an object that is not graspable: the objects resting on it, plus the
  objects in every smallest C_k(i); the **closure** adds the blockers of blockers.

Acceptable next removals: {target} when the target is graspable; otherwise the free objects of
the target's closure (all free objects if, through a cycle, none is). Each acceptable object is
ranked by the size of the target's closure once it is gone (fewest removals still needed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import fcl
import numpy as np
import trimesh

from unveiler.core.geometry import N_ROTATIONS, GripperSpec, bin_angle
from unveiler.sim.objects import ObjectModel
from unveiler.sim.world import World

SIDE_MARGIN = 0.005
VERTICAL_CONTACT = math.cos(math.radians(60))


@dataclass(frozen=True)
class OracleLabels:
    """The oracle's answer for the current state (bodies are simulator body ids).

    Attributes:
        target_graspable: the target can be grasped now.
        acceptable: acceptable next removals, best ranked first.
        removals_needed: for each acceptable body, removals still needed after it (the
            target's closure size once it is gone); for the target itself 0.
        closure: every body that must go before the target can be grasped.
        rests_on: body -> bodies it rests on.
    """

    target_graspable: bool
    acceptable: tuple[int, ...]
    removals_needed: dict[int, int]
    closure: frozenset[int]
    rests_on: dict[int, frozenset[int]] = field(default_factory=dict)

    @property
    def total_removals(self) -> int:
        """Objects to remove before the target, under the oracle's model."""
        return len(self.closure)


def _convex_pieces(model: ObjectModel) -> list[fcl.Convex]:
    """The model's collision geometry as solid convex pieces: its hull, or one convex per part
    of a concave model (solid, so a finger inside a bottle's body hits it, and a cup stays open)."""
    hulls = [trimesh.Trimesh(vertices=part).convex_hull for part in model.parts] if model.parts else [None]
    pieces = []
    for hull in hulls:
        vertices = model.vertices if hull is None else np.asarray(hull.vertices, dtype=np.float64)
        faces = model.faces if hull is None else np.asarray(hull.faces, dtype=np.int32)
        pieces.append(fcl.Convex(vertices, len(faces), np.hstack([np.full((len(faces), 1), 3), faces]).ravel()))
    return pieces


class Oracle:
    """Ground-truth labels for a :class:`World` (reads poses and contacts; changes nothing)."""

    def __init__(self, gripper: GripperSpec | None = None) -> None:
        self.gripper = gripper or GripperSpec()
        self.finger_length = self.gripper.finger_length
        self._geometry: dict[str, list[fcl.Convex]] = {}
        g = self.gripper
        self._finger = fcl.Box(g.finger_width, g.finger_thickness, self.finger_length)

    def _objects(self, world: World) -> dict[int, list[fcl.CollisionObject]]:
        """body -> its convex pieces placed at the body's current pose."""
        objects = {}
        for body, info in world.objects.items():
            if info.model.name not in self._geometry:
                self._geometry[info.model.name] = _convex_pieces(info.model)
            position, rotation = world.body_pose(body)
            objects[body] = [fcl.CollisionObject(piece, fcl.Transform(rotation, position)) for piece in self._geometry[info.model.name]]
        return objects

    @staticmethod
    def rests_on(world: World) -> dict[int, frozenset[int]]:
        """body -> the bodies it rests on."""
        support: dict[int, set[int]] = {b: set() for b in world.objects}
        world.client.performCollisionDetection()  # contacts of the current poses, without stepping
        for a in world.objects:
            for contact in world.client.getContactPoints(bodyA=a):
                b = contact[2]
                if b not in world.objects or b == a:
                    continue
                normal_on_b = np.asarray(contact[7])  # points from B toward A
                if normal_on_b[2] > VERTICAL_CONTACT:
                    support[a].add(b)
        return {b: frozenset(s) for b, s in support.items()}

    def world_vertices(self, world: World, body: int) -> np.ndarray:
        position, rotation = world.body_pose(body)
        return world.objects[body].model.vertices @ rotation.T + position

    def blocking_sets(self, world: World, body: int, objects: dict[int, list[fcl.CollisionObject]]) -> list[frozenset[int]]:
        """C_k for each bin whose aperture fits (a list over the fitting bins only)."""
        g = self.gripper
        vertices = self.world_vertices(world, body)
        centre = vertices[:, :2].mean(axis=0)
        z = g.grasp_height + self.finger_length / 2
        sets = []
        for k in range(N_ROTATIONS):
            theta = bin_angle(k)
            across = np.array([-math.sin(theta), math.cos(theta)])
            offsets = (vertices[:, :2] - centre) @ across
            width = float(offsets.max() - offsets.min())
            aperture = max(width + 2 * SIDE_MARGIN, g.aperture_min)
            if aperture > g.aperture_max:
                continue
            middle = centre + across * (offsets.max() + offsets.min()) / 2
            rotation = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
            hit: set[int] = set()
            boxes = [
                fcl.CollisionObject(self._finger, fcl.Transform(rotation, np.array([*(middle + side * across * (aperture / 2 + g.finger_thickness / 2)), z])))
                for side in (-1, 1)
            ]
            # The gap between the fingers too: a neighbour there would be grasped with the object.
            gap = fcl.Box(g.finger_width, aperture, self.finger_length)
            boxes.append(fcl.CollisionObject(gap, fcl.Transform(rotation, np.array([middle[0], middle[1], z]))))
            for box in boxes:
                for other, pieces in objects.items():
                    if other != body and other not in hit and any(fcl.collide(box, piece, fcl.CollisionRequest(), fcl.CollisionResult()) for piece in pieces):
                        hit.add(other)
            sets.append(frozenset(hit))
        return sets

    def graspable(self, world: World, body: int, require_fit: bool = True) -> bool:
        """``body`` is free (nothing rests on it) and, with ``require_fit``, some bin's finger fit
        hits no other object: the check of the ideal-removal transition model
        (:meth:`ClutterEnv.step_ideal`)."""
        if body not in world.objects:
            raise ValueError(f"body {body} is not in the world")
        if any(body in lowers for upper, lowers in self.rests_on(world).items() if upper != body):
            return False
        return not require_fit or any(not hit for hit in self.blocking_sets(world, body, self._objects(world)))

    def label(self, world: World, target: int) -> OracleLabels:
        """Acceptable next removals for retrieving ``target``."""
        if target not in world.objects:
            raise ValueError(f"target body {target} is not in the world")
        objects = self._objects(world)
        support = self.rests_on(world)
        on_top: dict[int, set[int]] = {b: set() for b in world.objects}
        for upper, lowers in support.items():
            for lower in lowers:
                on_top[lower].add(upper)
        fits = {b: self.blocking_sets(world, b, objects) for b in world.objects}

        def blockers(body: int, removed: frozenset[int]) -> frozenset[int] | None:
            """Direct blockers of ``body`` with ``removed`` gone; None when it is graspable."""
            above = frozenset(on_top[body]) - removed
            sets = [s - removed for s in fits[body]]
            if not above and any(not s for s in sets):
                return None
            smallest = min((len(s) for s in sets), default=0)
            sideways = frozenset().union(*(s for s in sets if len(s) == smallest)) if sets else frozenset()
            return above | sideways

        def closure(body: int, removed: frozenset[int]) -> frozenset[int]:
            found: set[int] = set()
            frontier = [body]
            while frontier:
                current = frontier.pop()
                direct = blockers(current, removed)
                for b in direct or ():
                    if b not in found and b != body:
                        found.add(b)
                        frontier.append(b)
            return frozenset(found)

        none_removed: frozenset[int] = frozenset()
        if blockers(target, none_removed) is None:
            return OracleLabels(True, (target,), {target: 0}, frozenset(), support)
        needed = closure(target, none_removed)
        free = [b for b in needed if not on_top[b]]
        if not free:
            free = [b for b in world.objects if b != target and not on_top[b]]
        after = {b: len(closure(target, frozenset({b}))) for b in free}
        ranked = tuple(sorted(free, key=lambda b: (after[b], b)))
        return OracleLabels(False, ranked, after, needed, support)
