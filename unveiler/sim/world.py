"""The PyBullet world: one client, the table, the objects, and stepping.

:class:`World` owns the pybullet client: every call goes through its
``pybullet_utils.bullet_client.BulletClient``, which passes the client id on each call, so
several worlds live side by side in one process and no module keeps global simulator state.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
import trimesh
from pybullet_utils.bullet_client import BulletClient
from scipy.spatial.transform import Rotation

from unveiler.core.records import atomic_path
from unveiler.sim.native_output import silenced_native_output
from unveiler.sim.objects import MAX_PARTS, ObjectModel

TIME_STEP = 1.0 / 240.0
TEXTURE_TILE = 0.05
"""Metres of an object's surface that one repeat of a texture covers in a ``textured`` world."""
TABLE_SIZE = 0.5
FLOOR_Z = -0.30
CLEARANCE = 0.002
"""Metres above the table a turned body is lifted to (:meth:`World.tip_over`), so it starts clear of it."""
"""A floor below the table catches objects pushed off it (they are then 'lost')."""


class SimulationFault(RuntimeError):
    """The physics state became invalid (NaN poses, objects through the table)."""


@dataclass
class BodyInfo:
    """What the world knows about one object body."""

    body: int
    model: ObjectModel


def box_mapped_mesh(vertices: np.ndarray, faces: np.ndarray, tile: float = TEXTURE_TILE) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A mesh with texture coordinates, so that a texture renders on it as a pattern.

    Every face gets its own three vertices and is projected onto the plane of the two axes
    its normal is least aligned with (box mapping): a cube's six sides each show the texture
    undistorted, and no face is a degenerate sliver of it.

    Args:
        vertices: (V, 3) float metres; faces: (F, 3) int triangles (outward normals).
        tile: metres of surface per texture repeat.

    Returns:
        (3F, 3) float64 vertices, (3F,) int32 triangle indices, (3F, 2) float64 texture
        coordinates and (3F, 3) float64 unit face normals, one per vertex.
    """
    corners = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]  # (F, 3, 3)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    dominant = np.abs(normals).argmax(axis=1)  # (F,) the axis each face looks along
    plane_axes = np.array([[1, 2], [0, 2], [0, 1]])[dominant]  # (F, 2) the axes it is projected on
    uv = np.take_along_axis(corners, plane_axes[:, None, :], axis=2) / tile  # (F, 3, 2)
    count = len(corners) * 3
    return corners.reshape(count, 3), np.arange(count, dtype=np.int32), uv.reshape(count, 2), np.repeat(normals, 3, axis=0)


def _write_textured_obj(path: Path, hull: trimesh.Trimesh) -> None:
    """``hull`` as a Wavefront .obj with :func:`box_mapped_mesh` texture coordinates.

    Written by hand because trimesh's writer adds a ``mtllib`` line naming a material file that
    pybullet's loader would then look for; the format here is three line kinds."""
    vertices, _, uvs, normals = box_mapped_mesh(hull.vertices, hull.faces)
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uvs]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
    lines += [f"f {k}/{k}/{k} {k + 1}/{k + 1}/{k + 1} {k + 2}/{k + 2}/{k + 2}" for k in range(1, len(vertices) + 1, 3)]
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")


class World:
    """A table-top world in DIRECT mode (or GUI on request) at 240 Hz.

    Args:
        gui: open the PyBullet GUI (needs a display).
        solver_iterations: constraint solver iterations per step.
        textured: build objects' visual shapes with texture coordinates
            (:func:`box_mapped_mesh`), so that ``changeVisualShape(textureUniqueId=...)`` shows
            a pattern on them (rendering for training data). Off by default: the simulator's
            own observations keep the shapes their shipped cases and weights were made with.
    """

    def __init__(self, gui: bool = False, solver_iterations: int = 50, textured: bool = False) -> None:
        with silenced_native_output():  # connecting prints 'argv[0]=' from C
            self.client = BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self.solver_iterations = solver_iterations
        self.textured = textured
        self._scratch: tempfile.TemporaryDirectory[str] | None = None
        self._part_files: dict[str, list[str]] = {}  # model name -> its parts' .obj files
        self._visual_files: dict[str, list[str]] = {}  # the same with texture coordinates when textured
        self._build()

    def _build(self) -> None:
        solver_iterations = self.solver_iterations
        self.client.setPhysicsEngineParameter(fixedTimeStep=TIME_STEP, numSolverIterations=solver_iterations, deterministicOverlappingPairs=1)
        self.client.setGravity(0, 0, -9.81)
        half = TABLE_SIZE / 2
        table_shape = self.client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[half, half, 0.025])
        table_visual = self.client.createVisualShape(pybullet.GEOM_BOX, halfExtents=[half, half, 0.025], rgbaColor=[0.55, 0.45, 0.35, 1])
        self.table = self.client.createMultiBody(0, table_shape, table_visual, basePosition=[0, 0, -0.025])
        floor_shape = self.client.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[2, 2, 0.01])
        self.floor = self.client.createMultiBody(0, floor_shape, -1, basePosition=[0, 0, FLOOR_Z - 0.01])
        self.client.changeDynamics(self.table, -1, lateralFriction=0.6)
        self.objects: dict[int, BodyInfo] = {}
        self._shapes: dict[str, tuple[int, int]] = {}

    def reset(self) -> None:
        """Empty the world (a fresh physics state: results do not depend on what ran before)."""
        self.client.resetSimulation()
        self._build()

    def close(self) -> None:
        """Disconnect the client (the world is unusable afterwards)."""
        scratch = getattr(self, "_scratch", None)
        if scratch is not None:
            self._scratch = None
            scratch.cleanup()
        client = getattr(self, "client", None)
        if client is None:
            return
        self.client = None  # type: ignore[assignment]
        try:
            client.disconnect()
        except Exception:  # noqa: BLE001 - already disconnected, or the interpreter is shutting down
            pass

    def __del__(self) -> None:  # a dropped world must not leak its physics server
        self.close()

    # -- objects -------------------------------------------------------------------------------

    def _shape(self, model: ObjectModel, colour: tuple[float, float, float, float]) -> tuple[int, int]:
        if model.name not in self._shapes:
            if model.parts:
                self._shapes[model.name] = self._compound_shape(model)
            else:
                collision = self.client.createCollisionShape(pybullet.GEOM_MESH, vertices=model.vertices.tolist())
                if self.textured:
                    vertices, indices, uvs, normals = box_mapped_mesh(model.vertices, model.faces)
                    visual = self.client.createVisualShape(
                        pybullet.GEOM_MESH,
                        vertices=vertices.tolist(),
                        indices=indices.tolist(),
                        uvs=uvs.tolist(),
                        normals=normals.tolist(),
                        rgbaColor=list(colour),
                    )
                else:
                    visual = self.client.createVisualShape(
                        pybullet.GEOM_MESH, vertices=model.vertices.tolist(), indices=model.faces.ravel().tolist(), rgbaColor=list(colour)
                    )
                self._shapes[model.name] = (collision, visual)
        return self._shapes[model.name]

    def _compound_shape(self, model: ObjectModel) -> tuple[int, int]:
        """A concave object's collision and visual shapes: one convex mesh per part.

        pybullet builds a compound shape only from files (``createCollisionShapeArray`` takes
        no vertex arrays), so each part's hull is written once as an .obj into this world's
        scratch folder, which :meth:`close` removes; the files outlive :meth:`reset`.

        pybullet caches a mesh by its file name, even across ``resetSimulation`` and clients,
        so a file name must never be given to another geometry: each is named by the SHA-256
        of its part's vertices."""
        if self._scratch is None:
            self._scratch = tempfile.TemporaryDirectory(prefix="unveiler-shapes-")
        if model.name not in self._part_files:
            files, visual_files = [], []
            for part in model.parts:
                vertices = np.ascontiguousarray(part, dtype=np.float64)
                digest = hashlib.sha256(vertices.tobytes()).hexdigest()
                path = Path(self._scratch.name) / f"{digest}.obj"
                hull = trimesh.Trimesh(vertices=vertices).convex_hull
                if not path.exists():
                    hull.export(str(path), file_type="obj")
                files.append(str(path))
                if self.textured:
                    visual_path = Path(self._scratch.name) / f"{digest}-uv.obj"
                    if not visual_path.exists():
                        _write_textured_obj(visual_path, hull)
                    visual_files.append(str(visual_path))
            self._part_files[model.name] = files
            self._visual_files[model.name] = visual_files or files
        files = self._part_files[model.name]
        kinds = [pybullet.GEOM_MESH] * len(files)
        collision = self.client.createCollisionShapeArray(shapeTypes=kinds, fileNames=files)
        visual = self.client.createVisualShapeArray(shapeTypes=kinds, fileNames=self._visual_files[model.name])
        if collision < 0 or visual < 0 or len(model.parts) > MAX_PARTS:
            raise SimulationFault(f"pybullet could not build the compound shape of {model.name} ({len(model.parts)} parts, at most {MAX_PARTS})")
        return collision, visual

    def add_object(self, model: ObjectModel, position, orientation=(0.0, 0.0, 0.0, 1.0), colour=(0.3, 0.5, 0.8, 1.0), frame: str = "body") -> int:
        """Add ``model`` with its centre of mass at ``position`` (metres) and quaternion xyzw
        ``orientation`` of its ``frame``: ``"body"`` (the frame of ``model.vertices``) or
        ``"principal"`` (its principal inertial frame, what :meth:`pose` returns and case files
        store, so that ``add_object(model, *pose(b), frame="principal")`` puts an object back
        exactly where it was)."""
        if frame not in ("body", "principal"):
            raise ValueError(f"frame must be 'body' or 'principal', got {frame!r}")
        collision, visual = self._shape(model, colour)
        principal = Rotation.from_matrix(model.inertia_rotation)
        inertia_quat = principal.as_quat().tolist()  # xyzw, as pybullet wants
        if frame == "principal":
            orientation = (Rotation.from_quat(list(map(float, orientation))) * principal.inv()).as_quat()
        body = self.client.createMultiBody(
            baseMass=model.mass,
            baseCollisionShapeIndex=collision,
            baseVisualShapeIndex=visual,
            basePosition=list(map(float, position)),
            baseOrientation=list(map(float, orientation)),
            baseInertialFramePosition=[0, 0, 0],
            baseInertialFrameOrientation=inertia_quat,
        )
        self.client.changeDynamics(
            body, -1, localInertiaDiagonal=model.inertia.tolist(), lateralFriction=model.friction, spinningFriction=0.002, rollingFriction=0.001
        )
        if model.parts:  # a compound visual takes its colour from the body
            self.client.changeVisualShape(body, -1, rgbaColor=list(colour))
        self.objects[body] = BodyInfo(body, model)
        return body

    def remove_object(self, body: int) -> None:
        self.client.removeBody(body)
        self.objects.pop(body, None)

    def pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,) of the centre of mass, quaternion xyzw (4,) of the principal inertial
        frame): what pybullet reports for a base, and what case files store. It is not the
        orientation of ``model.vertices``' frame: that is :meth:`body_pose`."""
        position, orientation = self.client.getBasePositionAndOrientation(body)
        return np.asarray(position), np.asarray(orientation)

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), rotation matrix (3, 3)) that map the body's model vertices to world
        coordinates: ``world = vertices @ rotation.T + position``."""
        position, orientation = self.pose(body)
        principal = Rotation.from_matrix(self.objects[body].model.inertia_rotation)
        return position, (Rotation.from_quat(orientation) * principal.inv()).as_matrix()

    def positions(self) -> dict[int, np.ndarray]:
        """Centre-of-mass position (3,) of every object body."""
        return {b: self.pose(b)[0] for b in self.objects}

    def aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.client.getAABB(body)
        return np.asarray(lo), np.asarray(hi)

    def top_height(self) -> float:
        """Highest point of any object (metres), 0 with none."""
        return max((self.aabb(b)[1][2] for b in self.objects), default=0.0)

    # -- state ---------------------------------------------------------------------------------

    def save_state(self) -> tuple[int, frozenset[int]]:
        """Save the full physics state in memory (poses, velocities, contacts): exact, but only
        restorable while the same bodies exist (a PyBullet rule). For a state that survives
        removals or another process, export the scene as a case file instead."""
        return self.client.saveState(), frozenset(self.objects)

    def restore_state(self, state: tuple[int, frozenset[int]]) -> None:
        """Restore a :meth:`save_state` state; raises SimulationFault if bodies changed since."""
        state_id, bodies = state
        if bodies != frozenset(self.objects):
            raise SimulationFault(
                f"cannot restore: the objects changed since the state was saved (removed {sorted(bodies - set(self.objects))}, added {sorted(set(self.objects) - bodies)})"
            )
        self.client.restoreState(stateId=state_id)

    # -- stepping ------------------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.client.stepSimulation()

    def settle(self, max_steps: int = 720, speed_tolerance: float = 0.01, check_every: int = 24) -> int:
        """Step until every object moves slower than ``speed_tolerance`` m/s (or ``max_steps``).
        Returns the steps taken."""
        steps = 0
        while steps < max_steps:
            self.step(check_every)
            steps += check_every
            if all(np.linalg.norm(self.client.getBaseVelocity(b)[0]) < speed_tolerance for b in self.objects):
                break
        return steps

    def tip_over(self, body: int, axis: Sequence[float] = (1.0, 0.0)) -> None:
        """Turn ``body`` a quarter turn about the horizontal world axis ``axis`` ((x, y), any
        length) through its centre of mass, lift it until its lowest point clears the table,
        and let the scene settle: an object knocked over by a push, for robustness tests of
        what reads the scene (a target matcher must find a target that no longer rests as its
        reference shows). Neighbours it now overlaps are pushed aside by the settling."""
        if body not in self.objects:
            raise ValueError(f"body {body} is not an object of this world (objects: {sorted(self.objects)})")
        horizontal = np.asarray(axis, dtype=np.float64)
        if horizontal.shape != (2,) or not np.all(np.isfinite(horizontal)) or not np.linalg.norm(horizontal) > 0:
            raise ValueError(f"axis must be a non-zero horizontal direction (x, y), got {axis!r}")
        turn = Rotation.from_rotvec(np.pi / 2 * np.append(horizontal / np.linalg.norm(horizontal), 0.0))
        position, orientation = self.pose(body)
        self.client.resetBasePositionAndOrientation(body, position.tolist(), (turn * Rotation.from_quat(orientation)).as_quat().tolist())
        lowest = self.aabb(body)[0][2]
        if lowest < CLEARANCE:
            self.client.resetBasePositionAndOrientation(body, (position + [0.0, 0.0, CLEARANCE - lowest]).tolist(), self.pose(body)[1].tolist())
        self.settle()

    def check_state(self) -> None:
        """Raise SimulationFault for NaN poses or objects sunk into the table."""
        for body in self.objects:
            position, _ = self.pose(body)
            if not np.all(np.isfinite(position)):
                raise SimulationFault(f"body {body} has a non-finite position {position.tolist()}")
            # Below the slab and well inside its edges: it tunnelled through (one that fell off
            # an edge can bounce under the table's rim, so the edges are left out).
            _, hi = self.aabb(body)
            inside = abs(position[0]) < TABLE_SIZE / 2 - 0.06 and abs(position[1]) < TABLE_SIZE / 2 - 0.06
            if inside and hi[2] < -0.005:
                raise SimulationFault(f"body {body} fell through the table (top at z = {hi[2]:.3f} m)")

    def off_table(self, body: int) -> bool:
        """True when a body's centre has left the table top (fallen or outside the workspace)."""
        position, _ = self.pose(body)
        return bool(abs(position[0]) > TABLE_SIZE / 2 or abs(position[1]) > TABLE_SIZE / 2 or position[2] < -0.01)

    def contacts(self, body_a: int, body_b: int | None = None) -> list:
        return self.client.getContactPoints(bodyA=body_a) if body_b is None else self.client.getContactPoints(bodyA=body_a, bodyB=body_b)
