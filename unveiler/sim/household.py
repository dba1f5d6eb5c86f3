"""The ``household`` object library: procedural families at the scale of real tabletop objects.

The compact library (:mod:`unveiler.sim.objects`, 4-8 cm) is easier than the paper's YCB and
KIT objects, which are 5-15 cm across and up to 25 cm tall. This library makes household-scale
objects with trimesh, no download: ten families, :data:`PER_FAMILY` instances each, every one a
pure function of its family and index (``household/<family>/<index>``).

| family | what | across (cm) | tall (cm) | kg | shape |
|---|---|---|---|---|---|
| carton | boxes and cartons (tea, cereal, milk) | 6.4-15.5 | 5.0-20.0 | 0.07-0.95 | convex |
| can | cylinders and cans | 5.6-9.0 | 6.0-15.8 | 0.18-0.89 | convex |
| bottle | a body, a shoulder and a neck | 5.7-8.9 | 15.7-23.8 | 0.30-0.91 | 3 convex parts |
| bowl | an open bowl, flared walls | 8.0-11.9 | 4.0-6.8 | 0.10-0.26 | concave, 13 parts |
| cup | an open cup | 6.0-8.9 | 7.1-12.0 | 0.05-0.15 | concave, 13 parts |
| mug | a cup with a handle | 9.5-12.4 | 8.0-10.9 | 0.21-0.43 | concave, 16 parts |
| tool | a handle with a head (hammer, spatula, brush) | 13.3-19.1 | 2.9-5.0 | 0.08-0.18 | 2 convex parts |
| flat_pack | flat packs and books lying flat | 10.3-19.5 | 2.9-4.4 | 0.17-0.62 | convex |
| blob | irregular convex stones and fruit | 5.1-12.6 | 4.1-9.8 | 0.07-0.37 | convex |
| toy | non-convex chains of 2-4 lumps | 6.3-18.1 | 4.4-7.3 | 0.05-0.17 | 2-4 convex parts |

(The ranges are those of the 50 built instances, as modelled, upright.)

Concave objects are unions of convex parts (:attr:`ObjectModel.parts`), each a collision
convex hull in the simulator, so a cup is open and something can lie in a bowl. Masses come
from the parts' volume and a per-family density (a hollow bowl's walls, a filled can), clipped
to :data:`MASS_RANGE` (0.05-1.5 kg). Each object's lateral friction is drawn from
:data:`FRICTION_RANGE`. Most objects have a horizontal side narrower than the planners'
largest aperture (10 cm); some bowls and toys (narrow side up to 12 cm) do not, as on a real
table. Tall objects may fall over when dropped or pushed.

Split rule (fixed): the families in :data:`UNSEEN_FAMILIES` are held out whole (never in
training), and in the other families an instance whose index is 4 modulo 5 is held out too.
``seen`` is the rest. So the unseen set holds both new instances of known families and
families no training scene contains.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
import trimesh

from unveiler.sim.objects import ObjectModel, ObjectSet, ObjectSetError, model_from_parts

FAMILIES = ("carton", "can", "bottle", "bowl", "cup", "mug", "tool", "flat_pack", "blob", "toy")
UNSEEN_FAMILIES = frozenset({"bottle", "mug", "toy"})
"""Families held out whole from training: a bottle's neck, a mug's handle and a non-convex toy
are shapes the seen families do not have."""
PER_FAMILY = 50
MASS_RANGE = (0.05, 1.5)
"""kg: every household object's mass is clipped to this range."""
FRICTION_RANGE = (0.5, 1.0)
"""Lateral friction coefficient of an object, drawn uniformly per object (cardboard to rubber;
the table's is 0.6 and the fingers' 1.0)."""
DENSITY = {
    "carton": 400.0,  # cardboard packs, part full
    "can": 1000.0,  # filled cans
    "bottle": 800.0,  # filled plastic bottles
    "bowl": 1800.0,  # ceramic walls
    "cup": 1100.0,  # plastic walls
    "mug": 2000.0,  # ceramic walls and handle
    "tool": 700.0,  # wood and plastic
    "flat_pack": 800.0,  # books and packs
    "blob": 1200.0,  # stones and fruit
    "toy": 900.0,  # solid plastic
}
"""kg/m^3 of each family's material over the volume of its parts."""


def household_split(family: str, index: int) -> str:
    """The fixed split rule: a held-out family, or index 4 modulo 5, is ``unseen``."""
    return "unseen" if family in UNSEEN_FAMILIES or index % 5 == 4 else "seen"


def household_names(split: str) -> list[str]:
    """The names of a split's objects (``"seen"``, ``"unseen"`` or ``"all"``), in a fixed order."""
    if split not in ("seen", "unseen", "all"):
        raise ValueError(f"split must be 'seen', 'unseen' or 'all', got {split!r}")
    return [f"household/{f}/{i}" for f in FAMILIES for i in range(PER_FAMILY) if split in ("all", household_split(f, i))]


def household_set(split: str = "unseen") -> ObjectSet:
    """The library's ``"seen"``, ``"unseen"`` or ``"all"`` objects as an
    :class:`~unveiler.sim.objects.ObjectSet` named ``household-<split>`` (built lazily)."""
    names = household_names(split)
    return ObjectSet(f"household-{split}", tuple(names), tuple(functools.partial(household_model_by_name, n) for n in names))


def household_model_by_name(name: str) -> ObjectModel:
    """``household/<family>/<index>`` as a model; ObjectSetError for another name."""
    parts = name.split("/")
    if len(parts) != 3 or parts[0] != "household" or parts[1] not in FAMILIES or not parts[2].isdigit() or int(parts[2]) >= PER_FAMILY:
        raise ObjectSetError(f"unknown object {name!r}: household objects are household/<family>/<0..{PER_FAMILY - 1}> with family in {FAMILIES}")
    return household_model(parts[1], int(parts[2]))


# A pure function of (family, index): memoised like unveiler.sim.objects.procedural_model.
@functools.cache
def household_model(family: str, index: int) -> ObjectModel:
    """Object ``index`` of ``family``; the same pair always gives the same object."""
    if family not in FAMILIES:
        raise ValueError(f"household family must be one of {FAMILIES}, got {family!r}")
    if not 0 <= index < PER_FAMILY:
        raise ValueError(f"household index must be in 0..{PER_FAMILY - 1}, got {index}")
    rng = np.random.default_rng([11, FAMILIES.index(family), index])
    parts = _BUILDERS[family](rng)
    friction = float(rng.uniform(*FRICTION_RANGE))
    return model_from_parts(f"household/{family}/{index}", parts, DENSITY[family], MASS_RANGE, friction)


# -- the families: each returns convex trimesh parts in metres, resting on z = 0 ------------------


def _box(extents: tuple[float, float, float], centre: tuple[float, float, float] = (0, 0, 0), yaw: float = 0.0) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_transform(trimesh.transformations.rotation_matrix(yaw, (0, 0, 1)))
    box.apply_translation(centre)
    return box


def _frustum(r_bottom: float, r_top: float, z0: float, z1: float, sections: int = 24) -> trimesh.Trimesh:
    """A convex frustum of a cone (a cylinder when the radii are equal) from z0 to z1."""
    angles = np.linspace(0, 2 * math.pi, sections, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    points = np.vstack([np.column_stack([ring * r_bottom, np.full(sections, z0)]), np.column_stack([ring * r_top, np.full(sections, z1)])])
    return trimesh.Trimesh(vertices=points).convex_hull


def _open_vessel(radius: float, height: float, wall: float, flare: float, segments: int = 12) -> list[trimesh.Trimesh]:
    """A bottom disc and ``segments`` convex wall pieces: an open cup or bowl whose outer radius
    grows from ``radius`` at the bottom to ``radius * flare`` at the rim. 12 walls keep a mug
    (and its 3 handle bars) within pybullet's 16 parts per compound shape."""
    bottom = wall * 1.5
    parts = [_frustum(radius, radius + (radius * flare - radius) * bottom / height, 0.0, bottom)]
    for k in range(segments):
        a0, a1 = 2 * math.pi * k / segments, 2 * math.pi * (k + 1) / segments
        points = []
        for a in (a0, a1):
            for z, r in ((bottom, radius + (radius * flare - radius) * bottom / height), (height, radius * flare)):
                for rr in (r - wall, r):
                    points.append((rr * math.cos(a), rr * math.sin(a), z))
        parts.append(trimesh.Trimesh(vertices=np.array(points)).convex_hull)
    return parts


def _carton(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    length, width, height = rng.uniform(0.06, 0.16), rng.uniform(0.04, 0.09), rng.uniform(0.05, 0.20)
    return [_box((length, width, height), (0, 0, height / 2))]


def _can(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius, height = rng.uniform(0.028, 0.045), rng.uniform(0.06, 0.16)
    return [_frustum(radius, radius, 0.0, height)]


def _bottle(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius, body = rng.uniform(0.028, 0.045), rng.uniform(0.10, 0.17)
    shoulder, neck_radius = rng.uniform(0.02, 0.04), rng.uniform(0.012, 0.018)
    neck = min(rng.uniform(0.02, 0.04), 0.25 - body - shoulder)
    return [
        _frustum(radius, radius, 0.0, body),
        _frustum(radius, neck_radius, body, body + shoulder),
        _frustum(neck_radius, neck_radius, body + shoulder, body + shoulder + neck, sections=16),
    ]


def _bowl(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    flare = rng.uniform(1.15, 1.35)
    rim = rng.uniform(0.04, 0.06)
    return _open_vessel(rim / flare, rng.uniform(0.04, 0.07), rng.uniform(0.004, 0.006), flare)


def _cup(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    flare = rng.uniform(1.0, 1.15)
    rim = rng.uniform(0.03, 0.045)
    return _open_vessel(rim / flare, rng.uniform(0.07, 0.12), rng.uniform(0.003, 0.005), flare)


def _mug(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radius, height, wall = rng.uniform(0.035, 0.045), rng.uniform(0.08, 0.11), rng.uniform(0.004, 0.006)
    parts = _open_vessel(radius, height, wall, 1.0)
    reach, thick, grip = rng.uniform(0.025, 0.035), rng.uniform(0.008, 0.012), rng.uniform(0.045, 0.065)
    z_low, z_high = height / 2 - grip / 2, height / 2 + grip / 2
    parts.append(_box((reach, thick, thick), (radius + reach / 2 - wall / 2, 0, z_low)))
    parts.append(_box((reach, thick, thick), (radius + reach / 2 - wall / 2, 0, z_high)))
    parts.append(_box((thick, thick, grip + thick), (radius + reach - thick / 2, 0, height / 2)))
    return parts


def _tool(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    handle, thick, wide = rng.uniform(0.10, 0.15), rng.uniform(0.025, 0.035), rng.uniform(0.02, 0.03)
    head_length, head_width, head_height = rng.uniform(0.03, 0.05), rng.uniform(0.03, 0.08), rng.uniform(thick, 0.05)
    return [
        _box((handle, wide, thick), (-handle / 2, 0, thick / 2)),
        _box((head_length, head_width, head_height), (head_length / 2 - 0.002, 0, head_height / 2)),
    ]


def _flat_pack(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    length, width, height = rng.uniform(0.10, 0.20), rng.uniform(0.06, 0.10), rng.uniform(0.028, 0.045)
    return [_box((length, width, height), (0, 0, height / 2))]


def _lump(rng: np.random.Generator, radii: np.ndarray, centre: np.ndarray, points: int = 28) -> trimesh.Trimesh:
    directions = rng.normal(size=(points, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    hull = trimesh.Trimesh(vertices=directions * radii * rng.uniform(0.75, 1.0, size=(points, 1)) + centre).convex_hull
    return hull


def _blob(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    radii = rng.uniform([0.032, 0.025, 0.025], [0.07, 0.045, 0.06])
    return [_lump(rng, radii, np.zeros(3))]


def _toy(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    count = int(rng.integers(2, 5))
    parts, centre, heading = [], np.zeros(3), rng.uniform(0, 2 * math.pi)
    for _ in range(count):
        radii = rng.uniform([0.02, 0.018, 0.02], [0.035, 0.03, 0.04])
        parts.append(_lump(rng, radii, centre))
        heading += rng.uniform(-1.0, 1.0)
        step = 0.8 * float(radii[0]) + 0.02
        centre = centre + np.array([step * math.cos(heading), step * math.sin(heading), 0.0])
    return parts


_BUILDERS: dict[str, Callable[[np.random.Generator], list[trimesh.Trimesh]]] = {
    "carton": _carton,
    "can": _can,
    "bottle": _bottle,
    "bowl": _bowl,
    "cup": _cup,
    "mug": _mug,
    "tool": _tool,
    "flat_pack": _flat_pack,
    "blob": _blob,
    "toy": _toy,
}
