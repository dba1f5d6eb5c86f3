"""Cluttered scenes with controlled target occlusion, and JSON case files that replay them.

:func:`generate_scene` builds a scene for a :class:`SceneSpec` and a seed in a scratch world:

1. N is drawn uniformly from ``n_objects``; N models are drawn from the object set. For full
   occlusion the smallest-footprint model is the target and the largest the cover.
2. The target is dropped alone near the table centre and settles; the top camera's view of it
   alone gives its footprint (the visible-fraction denominator) and the target reference crop.
3. Occluders: ``"full"`` drops the cover centred on the target, ``"partial"`` drops one or two
   objects overlapping the target's edge, ``"none"`` drops nothing on it.
4. The other objects are dropped in free space packed around the target, then all settle.
5. The visible fraction v = target pixels seen from above / footprint pixels alone (DESIGN
   section 6) is measured on the fused heightmap; the scene is accepted when v suits the
   level (none: v > 0.8, partial: 0.2 <= v <= 0.8, full: v < 0.05) and at least the minimum
   count of objects is still on the table; otherwise the next attempt (seed, attempt) is tried.

The result is a :class:`SceneCase`: object names and settled poses, the target, the reference
crop and how it was made. Every environment instantiates scenes from cases, so a scene built
from a seed and a scene loaded from its JSON file run the same code and replay exactly.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull

from unveiler.core.geometry import Workspace
from unveiler.core.records import write_text_atomic
from unveiler.perception import mask_bboxes
from unveiler.sim.cameras import SimCamera, default_cameras
from unveiler.sim.household import household_model_by_name, household_set
from unveiler.sim.objects import ObjectModel, ObjectSet, ObjectSetError, footprint_radius, library_model
from unveiler.sim.observe import render_heightmap
from unveiler.sim.shapes import shapes_model_by_name, shapes_set
from unveiler.sim.world import World

OCCLUSION_LEVELS = ("none", "partial", "full")
PLACEMENTS = ("auto", "pack", "settle")
SETTLE_TRIES = 80
"""Candidate spots drawn per object by ``"settle"`` placement (the first free one is used, else
the freest)."""
CASE_SCHEMA = 1
MIN_TOP_HEIGHT = 0.025
"""Objects whose top is lower than this (metres) after settling are removed: with fingertips at
the 0.015 m grasp height, a parallel gripper cannot hold them."""
CASE_XY_LIMIT = 0.25 + 0.05
"""A case's object centres must lie within this many metres of the table centre in x and y
(the 0.5 m table's half size plus a 5 cm margin: a settled object may overhang an edge)."""
CASE_Z_RANGE = (-0.05, 0.5)
"""Metres: the range a case's object centre heights must lie in (on or just into the table top,
at most half a metre above it)."""
QUATERNION_TOLERANCE = 1e-2
"""A case's orientation quaternions must have a norm within this of 1 (they are normalised
when off by more than 1e-6); a zero or far-from-unit quaternion is rejected."""
MIN_CENTRE_GAP = 1e-3
"""Metres: two objects of a case whose centres are closer than this are one pose, rejected."""


class SceneError(RuntimeError):
    """No scene met the spec within the allowed attempts, or a case file is malformed."""


@dataclass(frozen=True)
class SceneSpec:
    """What scene to build.

    Attributes:
        n_objects: (lo, hi) inclusive range of object counts, N drawn uniformly.
        occlusion: ``"none"``, ``"partial"`` or ``"full"`` target occlusion (measured, not assumed).
        object_set: ``"seen"``, ``"unseen"``, ``"all"``, ``"procedural-seen"``,
            ``"procedural-unseen"``, ``"household-seen"``, ``"household-unseen"`` or
            ``"household-all"``, ``"shapes-seen"``, ``"shapes-unseen"`` or ``"shapes-all"``
            (names of the embedded libraries; ``shapes`` is for training perception), or an
            :class:`ObjectSet`.
        spread: standard deviation in metres of obstacle positions around the target
            (``"pack"`` placement).
        max_attempts: attempts before :class:`SceneError`.
        placement: how the other objects are placed: ``"pack"`` (the first release's
            generator, normal offsets of ``spread`` around the target, an object finding no free
            spot dropped onto the pile), ``"settle"`` (spawned above the freest of many spots of
            a disc sized by ``packing``, let fall and settled: works for large objects), or
            ``"auto"``: ``"pack"`` for the compact library (so its cases stay one
            distribution), ``"settle"`` for the household library and any other set.
        packing: ``"settle"`` placement's packing density, the fraction of a disc around the
            target that the objects' footprints fill (0 < packing <= 1; higher is denser).
    """

    n_objects: tuple[int, int] = (6, 9)
    occlusion: str = "partial"
    object_set: Any = "unseen"
    spread: float = 0.045
    max_attempts: int = 40
    placement: str = "auto"
    packing: float = 0.4

    def __post_init__(self) -> None:
        lo, hi = self.n_objects
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi <= 20):
            raise ValueError(f"SceneSpec.n_objects must be (lo, hi) integers with 1 <= lo <= hi <= 20, got {self.n_objects}")
        if self.occlusion not in OCCLUSION_LEVELS:
            raise ValueError(f"SceneSpec.occlusion must be one of {OCCLUSION_LEVELS}, got {self.occlusion!r}")
        if self.occlusion != "none" and lo < 2:
            raise ValueError("an occluded target needs at least 2 objects (n_objects lo >= 2)")
        if self.max_attempts < 1:
            raise ValueError("SceneSpec.max_attempts must be >= 1")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"SceneSpec.placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if not (isinstance(self.packing, (int, float)) and 0.0 < self.packing <= 1.0):
            raise ValueError(f"SceneSpec.packing must be a fraction in (0, 1], got {self.packing!r}")

    def resolved_placement(self) -> str:
        """``"pack"`` or ``"settle"``: what ``"auto"`` means for this spec's object set."""
        if self.placement != "auto":
            return self.placement
        compact = isinstance(self.object_set, str) and not self.object_set.startswith(("household-", "shapes-"))
        return "pack" if compact else "settle"

    def resolve_set(self) -> ObjectSet:
        if isinstance(self.object_set, ObjectSet):
            return self.object_set
        name = str(self.object_set)
        if name.startswith("procedural-"):
            return ObjectSet.procedural(name.removeprefix("procedural-"))
        if name.startswith("household-"):
            return household_set(name.removeprefix("household-"))
        if name.startswith("shapes-"):
            return shapes_set(name.removeprefix("shapes-"))
        return ObjectSet.default(name)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["object_set"] = self.object_set.name if isinstance(self.object_set, ObjectSet) else self.object_set
        data["n_objects"] = list(self.n_objects)
        return data


@dataclass(frozen=True)
class PlacedObject:
    """An object's model name and its settled pose (centre of mass, quaternion xyzw)."""

    name: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]

    @classmethod
    def of(cls, name: str, position: Any, orientation: Any) -> PlacedObject:
        """From any sequences of 3 and 4 numbers (JSON lists, numpy arrays, pybullet tuples)."""
        x, y, z = (float(v) for v in position)
        qx, qy, qz, qw = (float(v) for v in orientation)
        return cls(str(name), (x, y, z), (qx, qy, qz, qw))


@dataclass(frozen=True, eq=False)
class SceneCase:
    """A scene that replays exactly.

    Attributes:
        objects: placed objects; ``objects[target]`` is the target.
        target: index of the target in ``objects``.
        target_reference: (h, w) float32 top-down heights (metres) of the target alone.
        visible_fraction: the target's measured visible fraction when built.
        spec: the spec it was built for (as a dict) and ``seed``, ``attempts``, ``rejections``
            (why earlier attempts were rejected): its provenance.
    """

    objects: tuple[PlacedObject, ...]
    target: int
    target_reference: np.ndarray
    visible_fraction: float
    spec: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None
    attempts: int = 1
    rejections: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", checked_objects(self.objects, self.target, "SceneCase"))

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": CASE_SCHEMA,
            "seed": self.seed,
            "attempts": self.attempts,
            "rejections": self.rejections,
            "spec": self.spec,
            "target": self.target,
            "visible_fraction": self.visible_fraction,
            "target_reference": self.target_reference.astype(np.float64).tolist(),  # float32 -> exact decimal
            "objects": [{"name": o.name, "position": list(o.position), "orientation": list(o.orientation)} for o in self.objects],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "case") -> SceneCase:
        try:
            if data.get("schema") != CASE_SCHEMA:
                raise SceneError(f"{where}: case schema {data.get('schema')!r} is not {CASE_SCHEMA}")
            if not isinstance(data["objects"], list):
                raise SceneError(f"{where}: 'objects' must be a list of objects, got {type(data['objects']).__name__}")
            objects = tuple(_placed(o, i, where) for i, o in enumerate(data["objects"]))
            target = data["target"]
            if isinstance(target, bool) or not isinstance(target, int):
                raise SceneError(f"{where}: 'target' must be an integer index into the objects, got {target!r}")
            objects = checked_objects(objects, target, where)
            reference = np.asarray(data["target_reference"], dtype=np.float32)
            if reference.ndim != 2 or reference.size == 0 or not np.all(np.isfinite(reference)):
                raise SceneError(f"{where}: 'target_reference' must be a non-empty 2-D array of finite heights in metres, got shape {reference.shape}")
            visible = float(data["visible_fraction"])
            if not 0.0 <= visible <= 1.5:  # a settled target can show slightly more than its footprint alone
                raise SceneError(f"{where}: 'visible_fraction' must be a finite fraction in [0, 1.5], got {data['visible_fraction']!r}")
            return cls(
                objects,
                target,
                reference,
                visible,
                data.get("spec", {}),
                data.get("seed"),
                int(data.get("attempts", 1)),
                dict(data.get("rejections", {})),
            )
        except SceneError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SceneError(f"{where}: malformed case ({type(exc).__name__}: {exc})") from None

    def save(self, path: str | os.PathLike[str]) -> Path:
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SceneCase:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise SceneError(f"cannot read case file {path}: {exc}") from None
        if not isinstance(data, dict):
            raise SceneError(f"{path}: a case file holds a JSON object, got {type(data).__name__}")
        return cls.from_dict(data, where=str(path))


def _placed(entry: Any, i: int, where: str) -> PlacedObject:
    """Object ``i`` of a case file's ``objects`` list: a name, a 3-vector and a 4-vector."""
    if not isinstance(entry, dict):
        raise SceneError(f"{where}: object {i} must be a JSON object with name, position and orientation, got {type(entry).__name__}")
    name, position, orientation = entry.get("name"), entry.get("position"), entry.get("orientation")
    if not isinstance(name, str) or not name:
        raise SceneError(f"{where}: object {i} needs a non-empty string 'name', got {name!r}")
    for field_name, value, size in (("position", position, 3), ("orientation", orientation, 4)):
        if not isinstance(value, list) or len(value) != size or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise SceneError(f"{where}: object {i} ({name}): {field_name!r} must be a list of {size} numbers, got {value!r}")
    return PlacedObject.of(name, position, orientation)


def checked_objects(objects: Sequence[PlacedObject], target: int, where: str) -> tuple[PlacedObject, ...]:
    """The case's objects, checked physically, with their quaternions normalised.

    Each centre must be finite and inside the workspace (|x|, |y| <= :data:`CASE_XY_LIMIT`,
    z in :data:`CASE_Z_RANGE`, metres); each quaternion (xyzw) finite with a norm within
    :data:`QUATERNION_TOLERANCE` of 1 (normalised when off by more than 1e-6, so that stored
    cases replay bit for bit); no two centres closer than :data:`MIN_CENTRE_GAP`; ``target`` an
    index into ``objects``. Raises :class:`SceneError` naming ``where`` and the object."""
    if not objects:
        raise SceneError(f"{where}: a case needs at least one object")
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)) or not 0 <= int(target) < len(objects):
        raise SceneError(f"{where}: target {target!r} is not an index of one of the {len(objects)} objects (0..{len(objects) - 1})")
    checked = []
    for i, placed in enumerate(objects):
        label = f"{where}: object {i} ({placed.name})"
        position = np.asarray(placed.position, dtype=np.float64)
        quaternion = np.asarray(placed.orientation, dtype=np.float64)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise SceneError(f"{label}: position must be 3 finite numbers of metres, got {list(placed.position)}")
        if np.any(np.abs(position[:2]) > CASE_XY_LIMIT):
            raise SceneError(f"{label}: position x, y {position[:2].tolist()} is off the table (|x|, |y| <= {CASE_XY_LIMIT} m)")
        if not CASE_Z_RANGE[0] <= position[2] <= CASE_Z_RANGE[1]:
            raise SceneError(f"{label}: position z {position[2]} m is outside [{CASE_Z_RANGE[0]}, {CASE_Z_RANGE[1]}] m")
        if quaternion.shape != (4,) or not np.all(np.isfinite(quaternion)):
            raise SceneError(f"{label}: orientation must be 4 finite numbers (quaternion xyzw), got {list(placed.orientation)}")
        norm = float(np.linalg.norm(quaternion))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise SceneError(f"{label}: orientation {quaternion.tolist()} is not a unit quaternion (norm {norm:.6g}, expected 1 +- {QUATERNION_TOLERANCE})")
        if abs(norm - 1.0) > 1e-6:
            placed = PlacedObject.of(placed.name, position, quaternion / norm)
        checked.append(placed)
    centres = np.array([p.position for p in checked], dtype=np.float64)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    close = np.argwhere(np.triu(gaps < MIN_CENTRE_GAP))
    if close.size:
        a, b = (int(v) for v in close[0])
        raise SceneError(
            f"{where}: objects {a} ({checked[a].name}) and {b} ({checked[b].name}) are at one pose (centres {gaps[a, b] * 1000:.3g} mm apart, "
            f"at least {MIN_CENTRE_GAP * 1000:g} mm needed)"
        )
    return tuple(checked)


def model_by_name(name: str, object_set: ObjectSet | None = None) -> ObjectModel:
    """The model an object name refers to: an embedded-library name (``random_urdfs/017``,
    ``box/12``) or a name in ``object_set``."""
    if object_set is not None and name in object_set.names:
        return object_set.model(object_set.names.index(name))
    if name.startswith("household/"):
        return household_model_by_name(name)
    if name.startswith("shapes/"):
        return shapes_model_by_name(name)
    try:
        return library_model(name)
    except ObjectSetError:
        raise ObjectSetError(f"unknown object {name!r}: not in the embedded library" + (f" nor in set {object_set.name!r}" if object_set else "")) from None


def instantiate(world: World, case: SceneCase, object_set: ObjectSet | None = None) -> list[int]:
    """Add the case's objects to ``world`` at their poses; returns body ids in case order.

    A case stores each object's :meth:`World.pose` (its principal inertial frame's orientation),
    so the objects are added in that frame. (Until issue 18 they were added as if it were the
    model's own frame, which turned every object by its principal axes on replay: the scenes
    played were not the settled ones that were generated.)"""
    bodies = []
    for i, placed in enumerate(case.objects):
        colour = (0.85, 0.2, 0.2, 1.0) if i == case.target else _palette(i)
        bodies.append(world.add_object(model_by_name(placed.name, object_set), placed.position, placed.orientation, colour, frame="principal"))
    return bodies


def _palette(i: int) -> tuple[float, float, float, float]:
    hue = (0.13 + 0.37 * i) % 1.0
    return (0.3 + 0.5 * hue, 0.45 + 0.3 * (1 - hue), 0.55 + 0.35 * ((hue * 2) % 1), 1.0)


def _rest_height(model: ObjectModel) -> float:
    return float(-model.vertices[:, 2].min()) + 0.001


def _yaw_quaternion(rng: np.random.Generator) -> tuple[float, float, float, float]:
    yaw = float(rng.uniform(0, 2 * math.pi))
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def visible_fraction(labels: np.ndarray, target_body: int, footprint_px: int) -> float:
    """Target cells seen from above over its footprint cells when alone (DESIGN section 6)."""
    return float((labels == target_body).sum()) / max(footprint_px, 1)


def occlusion_holds(level: str, v: float) -> bool:
    if level == "none":
        return v > 0.8
    if level == "partial":
        return 0.2 <= v <= 0.8
    return v < 0.05


def generate_scene(spec: SceneSpec, seed: int, workspace: Workspace | None = None, cameras: Sequence[SimCamera] | None = None) -> SceneCase:
    """Build a scene meeting ``spec`` (deterministic for ``seed``); raises SceneError after
    ``spec.max_attempts`` failed attempts."""
    workspace = workspace or Workspace()
    top = (cameras or default_cameras())[0]
    object_set = spec.resolve_set()
    world = World()
    rejections: dict[str, int] = {}
    try:
        for attempt in range(spec.max_attempts):
            case = _attempt(world, spec, object_set, np.random.default_rng([seed, attempt]), workspace, top)
            if isinstance(case, SceneCase):
                return SceneCase(case.objects, case.target, case.target_reference, case.visible_fraction, spec.to_dict(), seed, attempt + 1, rejections)
            rejections[case] = rejections.get(case, 0) + 1
            world.reset()
    finally:
        world.close()
    raise SceneError(
        f"no scene met {spec.occlusion!r} occlusion with {spec.n_objects} objects in {spec.max_attempts} attempts (seed {seed}; rejected: {rejections})"
    )


def _attempt(world: World, spec: SceneSpec, object_set: ObjectSet, rng: np.random.Generator, workspace: Workspace, top: SimCamera) -> SceneCase | str:
    """One try: the scene, or the reason it was rejected."""
    lo, hi = spec.n_objects
    n = int(rng.integers(lo, hi + 1))
    models = object_set.sample(rng, n)
    radii = [footprint_radius(m) for m in models]
    if spec.occlusion == "full":
        order = np.argsort(radii)
        if radii[order[-1]] < 1.15 * radii[order[0]]:
            return "no_cover_large_enough"
        target_i, cover_i = int(order[0]), int(order[-1])
    else:
        target_i, cover_i = 0, None
    target_model = models[target_i]

    centre = rng.uniform(-0.06, 0.06, size=2)
    target_body = world.add_object(target_model, (*centre, _rest_height(target_model)), _yaw_quaternion(rng), (0.85, 0.2, 0.2, 1.0))
    world.settle(max_steps=240)
    alone = render_heightmap(world, [top], workspace)
    footprint = alone.labels == target_body
    footprint_px = int(footprint.sum())
    if footprint_px < 4:
        return "target_not_visible_alone"
    r0, c0, r1, c1 = mask_bboxes(footprint)[0]
    reference = np.pad(np.where(footprint, alone.heightmap, 0.0)[r0:r1, c0:c1], 2).astype(np.float32)
    target_xy = world.pose(target_body)[0][:2]

    placed: list[tuple[np.ndarray, float]] = [(target_xy, radii[target_i])]
    others = [i for i in range(n) if i != target_i]
    occluders: list[int] = []
    if spec.occlusion == "full":
        occluders = [] if cover_i is None else [cover_i]
    elif spec.occlusion == "partial":
        occluders = others[: int(rng.integers(1, min(2, len(others)) + 1))]
    # The packed neighbours go first, so that occluders dropped afterwards rest across the target
    # and its neighbours (as in a real pile) instead of sliding off a lone target.
    neighbours = [j for j in others if j not in occluders]
    if spec.resolved_placement() == "pack":
        for i in neighbours:
            xy = _free_spot(rng, placed, radii[i], target_xy, spec.spread)
            height = _rest_height(models[i]) if xy is not None else world.top_height() + _rest_height(models[i]) + 0.01
            if xy is None:  # no free spot: drop it onto the pile near the target
                xy = target_xy + rng.normal(0, spec.spread / 2, size=2)
            world.add_object(models[i], (*xy, height), _yaw_quaternion(rng), _palette(i))
            placed.append((xy, radii[i]))
            world.step(24)
    else:
        _settle_neighbours(world, rng, [models[i] for i in neighbours], [_palette(i) for i in neighbours], target_xy, models, spec.packing)
    world.settle(max_steps=480)
    target_xy = world.pose(target_body)[0][:2]
    target_top = world.aabb(target_body)[1][2]
    for i in occluders:
        model = models[i]
        if i == cover_i:
            xy = target_xy + rng.normal(0, 0.003, size=2)
        else:
            angle = rng.uniform(0, 2 * math.pi)
            xy = target_xy + (radii[target_i] * rng.uniform(0.3, 0.9) + 0.3 * radii[i]) * np.array([math.cos(angle), math.sin(angle)])
        world.add_object(model, (*xy, max(target_top, world.top_height()) + _rest_height(model) + 0.003), _yaw_quaternion(rng), _palette(i))
        world.step(24)
    world.settle(max_steps=960)

    # Like the authors' generator, drop objects that fell off the table or lie too flat for the
    # parallel gripper (top below MIN_TOP_HEIGHT), and give up if that takes the target.
    bodies = list(world.objects)
    for body in [b for b in bodies if world.off_table(b) or world.aabb(b)[1][2] < MIN_TOP_HEIGHT]:
        if body == target_body:
            return "target_off_table_or_flat"
        world.remove_object(body)
    world.settle(max_steps=240)
    if len(world.objects) < lo:
        return "too_few_objects_left"
    fused = render_heightmap(world, [top], workspace)
    v = visible_fraction(fused.labels, target_body, footprint_px)
    if not occlusion_holds(spec.occlusion, v):
        return f"visible_fraction_{'high' if v > 0.5 else 'low'}"
    objects: list[PlacedObject] = []
    target_index = 0
    for body, info in world.objects.items():
        position, orientation = world.pose(body)
        if body == target_body:
            target_index = len(objects)
        objects.append(PlacedObject.of(info.model.name, position, orientation))
    return SceneCase(tuple(objects), target_index, reference, v)


def _settle_neighbours(
    world: World,
    rng: np.random.Generator,
    neighbours: list[ObjectModel],
    colours: list[tuple[float, float, float, float]],
    centre: np.ndarray,
    scene_models: list[ObjectModel],
    packing: float,
) -> None:
    """``"settle"`` placement: each neighbour is spawned above the first free one of up to
    :data:`SETTLE_TRIES` spots of a disc around ``centre`` (the freest of them when none is
    free) and let fall onto what is there.

    The disc's radius makes the scene's footprints (convex hulls seen from above, all of
    ``scene_models``) fill ``packing`` of it; it is clipped to the table. A spot's freedom is
    its clearance from the objects already in the world, measured on their current bounding
    boxes, so a spot between settled objects is preferred over one on top of them; a neighbour
    is spawned just above the highest object under its own footprint, so it lands on the pile
    only where no free spot is left."""
    area = sum(_footprint_area(m) for m in scene_models)
    radius = min(math.sqrt(area / (math.pi * packing)), 0.22)
    for model, colour in zip(neighbours, colours):
        reach = footprint_radius(model)
        boxes = [world.aabb(b) for b in world.objects]
        best_xy, best_clearance = None, -np.inf
        for _ in range(SETTLE_TRIES):
            r, angle = radius * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            xy = np.clip(centre + r * np.array([math.cos(angle), math.sin(angle)]), -0.22 + reach / 2, 0.22 - reach / 2)
            clearance = min((_box_clearance(xy, reach, lo, hi) for lo, hi in boxes), default=np.inf)
            if clearance > best_clearance:
                best_xy, best_clearance = xy, clearance
            if clearance >= 0.0:
                break
        assert best_xy is not None
        below = [hi[2] for lo, hi in boxes if _box_clearance(best_xy, reach, lo, hi) < 0.0]
        height = max(below, default=0.0) + _rest_height(model) + 0.005
        world.add_object(model, (*best_xy, height), _yaw_quaternion(rng), colour)
        world.step(36)


def _box_clearance(xy: np.ndarray, reach: float, lo: np.ndarray, hi: np.ndarray) -> float:
    """Metres between a disc of radius ``reach`` at ``xy`` and an axis-aligned box's footprint
    (negative where they overlap)."""
    gap = np.maximum(np.maximum(lo[:2] - xy, xy - hi[:2]), 0.0)
    inside = float(np.min(np.minimum(xy - lo[:2], hi[:2] - xy)))
    distance = float(np.linalg.norm(gap)) if np.any(gap > 0) else -inside
    return distance - reach


def _footprint_area(model: ObjectModel) -> float:
    """Square metres of the model's convex hull seen from above, resting as modelled."""
    points = model.vertices[:, :2]
    hull = ConvexHull(points)
    return float(hull.volume)  # in 2-D, scipy's ConvexHull.volume is the area


def _free_spot(
    rng: np.random.Generator, placed: list[tuple[np.ndarray, float]], radius: float, centre: np.ndarray, spread: float, tries: int = 60
) -> np.ndarray | None:
    """A point near ``centre`` where a disc of ``radius`` overlaps no placed disc by more than
    a few millimetres (objects touch, as in clutter), inside the central 0.36 m of the table."""
    for _ in range(tries):
        xy = centre + rng.normal(0, spread, size=2)
        if np.any(np.abs(xy) > 0.18):
            continue
        if all(np.linalg.norm(xy - p) >= radius + r - 0.006 for p, r in placed):
            return xy
    return None
