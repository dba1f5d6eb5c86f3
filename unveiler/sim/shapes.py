"""The ``shapes`` library: random compound objects for training perception.

A segmenter trained on a handful of object families learns those families: on a shape it
never saw it reads a valley between two lobes, a step from a body to a neck or a handle's gap
as the contact between two objects, and splits the object (``reports/perception``). This
library is shape variety with no family: every object is 1-5 convex primitives (boxes,
cylinders, cones, capsules and irregular lumps) of random size, each joined to one placed
before it (beside it, on top of it or leaning into it, overlapping a little), scaled as a whole
to a largest horizontal extent of 4-20 cm, the range of both tiers, and at most 25 cm tall. Every object is a pure
function of its index (``shapes/<index>``).

It is for training only: no benchmark case uses it, and the split rule of the other libraries
(index 4 modulo 5 is ``unseen``) keeps a held-out part for checking what a model learned.
Masses come from the parts' summed volume (overlaps counted twice, a few percent) at
:data:`DENSITY`, clipped to :data:`MASS_RANGE`.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import trimesh

from unveiler.sim.objects import ObjectModel, ObjectSet, ObjectSetError, model_from_parts

COUNT = 1000
"""Objects in the library (``shapes/0`` .. ``shapes/999``)."""
EXTENT = (0.04, 0.20)
"""Metres: range of an object's largest horizontal extent."""
MAX_HEIGHT = 0.25
"""Metres: the tallest an object is as built (a tower of parts is scaled down to it, and then
spans less than EXTENT's lower end across)."""
PARTS = (1, 5)
"""Inclusive range of an object's convex part count."""
PRIMITIVES = ("box", "cylinder", "cone", "capsule", "lump")
DENSITY = 700.0
"""kg/m^3 over the parts' volume."""
MASS_RANGE = (0.03, 1.2)
FRICTION_RANGE = (0.5, 1.0)
MIN_PART_SIZE = 0.012
"""Metres: the thinnest side of a part after the whole object is scaled (thinner parts would
be slivers no depth camera resolves)."""


def shapes_split(index: int) -> str:
    """The fixed split rule of every library: index 4 modulo 5 is ``unseen``."""
    return "unseen" if index % 5 == 4 else "seen"


def shapes_names(split: str) -> list[str]:
    """The names of a split's objects (``"seen"``, ``"unseen"`` or ``"all"``), in index order."""
    if split not in ("seen", "unseen", "all"):
        raise ValueError(f"split must be 'seen', 'unseen' or 'all', got {split!r}")
    return [f"shapes/{i}" for i in range(COUNT) if split in ("all", shapes_split(i))]


def shapes_set(split: str = "seen") -> ObjectSet:
    """The library's ``"seen"``, ``"unseen"`` or ``"all"`` objects as an
    :class:`~unveiler.sim.objects.ObjectSet` named ``shapes-<split>`` (built lazily)."""
    names = shapes_names(split)
    return ObjectSet(f"shapes-{split}", tuple(names), tuple(functools.partial(shapes_model_by_name, n) for n in names))


def shapes_model_by_name(name: str) -> ObjectModel:
    """``shapes/<index>`` as a model; ObjectSetError for another name."""
    kind, _, index = name.partition("/")
    if kind != "shapes" or not index.isdigit() or int(index) >= COUNT:
        raise ObjectSetError(f"unknown object {name!r}: shapes objects are shapes/<0..{COUNT - 1}>")
    return shapes_model(int(index))


# A pure function of the index over a finite library: memoised as the other libraries' models.
@functools.cache
def shapes_model(index: int) -> ObjectModel:
    """Object ``index``; the same index always gives the same object."""
    if not 0 <= index < COUNT:
        raise ValueError(f"shapes index must be in 0..{COUNT - 1}, got {index}")
    rng = np.random.default_rng([17, index])
    parts = _compound(rng)
    return model_from_parts(f"shapes/{index}", parts, DENSITY, MASS_RANGE, float(rng.uniform(*FRICTION_RANGE)))


def _primitive(rng: np.random.Generator, kind: str) -> trimesh.Trimesh:
    """One convex part centred at the origin, sides of 0.3-1 (unitless: the object is scaled later)."""
    a, b, c = rng.uniform(0.3, 1.0, 3)
    if kind == "box":
        return trimesh.creation.box(extents=(a, b, c))
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=a / 2, height=c, sections=20)
    if kind == "cone":
        bottom, top = a / 2, a / 2 * rng.uniform(0.2, 0.9)
        angles = np.linspace(0, 2 * math.pi, 20, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        points = np.vstack([np.column_stack([ring * bottom, np.full(20, -c / 2)]), np.column_stack([ring * top, np.full(20, c / 2)])])
        return trimesh.Trimesh(vertices=points).convex_hull
    if kind == "capsule":
        return trimesh.creation.capsule(height=c, radius=a / 3, count=[10, 10])
    directions = rng.normal(size=(24, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return trimesh.Trimesh(vertices=directions * np.array([a, b, c]) / 2 * rng.uniform(0.7, 1.0, size=(24, 1))).convex_hull


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) transform: a random yaw, and a tilt of up to 90 degrees about a horizontal axis
    in half of the parts (lying cylinders, leaning boxes)."""
    yaw = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * math.pi), (0, 0, 1))
    if rng.random() < 0.5:
        return yaw
    tilt = trimesh.transformations.rotation_matrix(rng.uniform(0, math.pi / 2), (1, 0, 0))
    return np.asarray(yaw @ tilt)


def _compound(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """1-5 joined primitives, resting on z = 0, scaled to a largest horizontal extent in EXTENT."""
    count = int(rng.integers(PARTS[0], PARTS[1] + 1))
    parts: list[trimesh.Trimesh] = []
    for _ in range(count):
        part = _primitive(rng, str(rng.choice(PRIMITIVES)))
        part.apply_transform(_random_rotation(rng))
        if parts:
            anchor = parts[int(rng.integers(len(parts)))]
            # Beside (a horizontal direction) in most joints, on top in some: the object grows
            # sideways as tabletop objects do, with steps and necks where a part sits on another.
            if rng.random() < 0.7:
                heading = rng.uniform(0, 2 * math.pi)
                direction = np.array([math.cos(heading), math.sin(heading), rng.uniform(-0.2, 0.3)])
            else:
                direction = np.array([*rng.uniform(-0.3, 0.3, 2), 1.0])
            direction /= np.linalg.norm(direction)
            # Reach from the anchor's centre to just inside both surfaces along the direction:
            # the parts overlap by 10-30 % of the smaller one's reach, so they are one body.
            reach_anchor = float(np.max((anchor.vertices - anchor.centroid) @ direction))
            reach_part = float(np.max((part.vertices - part.centroid) @ -direction))
            gap = (reach_anchor + reach_part) - rng.uniform(0.1, 0.3) * min(reach_anchor, reach_part)
            part.apply_translation(anchor.centroid + gap * direction - part.centroid)
        parts.append(part)
    union = trimesh.util.concatenate(parts)
    if not isinstance(union, trimesh.Trimesh):
        raise ObjectSetError(f"cannot join {len(parts)} parts into one object")
    lo, hi = union.bounds
    scale = min(float(rng.uniform(*EXTENT)) / float(max(hi[:2] - lo[:2])), MAX_HEIGHT / float(hi[2] - lo[2]))
    for part in parts:
        part.apply_translation(-np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]))
        part.apply_scale(scale)
    thin = min(float(min(p.extents)) for p in parts)
    if thin < MIN_PART_SIZE:
        # Thicken every part about its own centre rather than drop it, so the object keeps its
        # layout; a few percent of objects get here.
        for part in parts:
            grow = np.maximum(MIN_PART_SIZE / np.maximum(part.extents, 1e-9), 1.0)
            centre = part.centroid.copy()
            part.apply_translation(-centre)
            part.apply_transform(np.diag([*grow, 1.0]))
            part.apply_translation(centre)
    return parts
