"""Object models for the simulator: an embedded default library and mesh folders.

Every object, whatever its source, becomes an :class:`ObjectModel`: a convex hull in metres
(the collision shape, also used as the visual shape so the cameras see what the physics
touches), centred on its centre of mass, with mass and principal inertia from trimesh.

The default library needs no download:

- ``random_urdfs``: the blob meshes of ``pybullet_data`` (ids 000..999 but the unreadable 168), rescaled so that
  their largest horizontal extent is a tabletop size (4-8 cm, drawn per object from its id);
- procedural shapes made with trimesh: boxes, cylinders and irregular convex hulls, 100 of each,
  every one determined by its kind and index.

The ``household`` tier's library (5-20 cm, concave shapes among them) is in
:mod:`unveiler.sim.household` (:func:`~unveiler.sim.household.household_set` names its splits).

Split rule (fixed, disjoint): an object whose index is 4 modulo 5 is ``unseen`` (evaluation),
every other is ``seen`` (training). :meth:`ObjectSet.from_folder` loads any folder of ``.obj``,
``.stl`` or ``.urdf`` files (YCB, KIT) the same way.
"""

from __future__ import annotations

import functools
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

PROCEDURAL_PER_KIND = 100
PROCEDURAL_KINDS = ("box", "cylinder", "hull")
RANDOM_URDF_COUNT = 1000
BROKEN_RANDOM_URDFS = frozenset({168})
"""random_urdfs whose .obj holds no mesh trimesh can read (found by loading all 1000); left out."""
TABLETOP_EXTENT = (0.04, 0.08)
"""Range in metres of an object's largest horizontal extent after rescaling."""
DENSITY = 400.0
"""kg/m^3 (a light plastic or cardboard object); masses are clipped to MASS_RANGE."""
MASS_RANGE = (0.03, 0.4)
MESH_SUFFIXES = (".obj", ".stl", ".urdf")
MAX_PARTS = 16
"""Most convex parts one object may have: pybullet builds at most 16 children per compound
shape and silently drops the rest."""
MIN_THICKNESS = 0.025
"""Thinnest extent in metres an object keeps after rescaling: thinner ones are stretched along
their thinnest principal axis, so that whichever face they settle on, their top stays above
the 0.015 m grasp height (flat shards are not graspable by a parallel gripper)."""


class ObjectSetError(ValueError):
    """An object file is missing or broken, or a set is empty; the message names the file."""


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One rigid object ready for the simulator.

    Attributes:
        name: unique within its set, e.g. ``"random_urdfs/017"`` or ``"box/12"``.
        vertices: (V, 3) float64 convex hull vertices in metres, centre of mass at the origin.
        faces: (F, 3) int32 triangles of the hull (outward normals).
        mass: kilograms.
        inertia: (3,) principal moments of inertia in kg m^2.
        inertia_rotation: (3, 3) rotation from the principal frame to the body frame.
        parts: for a concave object (a cup, a mug), its convex pieces as (V_i, 3) float64 vertex
            arrays in the same body frame: the simulator collides and renders their union, and
            ``vertices``/``faces`` are then the convex hull of all parts (what footprints and
            planners measure). Empty for a convex object, which is its hull.
        friction: lateral friction coefficient of the object's surface.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    mass: float
    inertia: np.ndarray
    inertia_rotation: np.ndarray
    parts: tuple[np.ndarray, ...] = ()
    friction: float = 1.0

    @property
    def extents(self) -> np.ndarray:
        """(3,) axis-aligned size in metres in the body frame."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)


def model_from_mesh(name: str, mesh: trimesh.Trimesh, rng: np.random.Generator | None = None, extent: float | None = None) -> ObjectModel:
    """Convex hull of ``mesh``, rescaled so its largest horizontal extent is ``extent`` metres
    (drawn from TABLETOP_EXTENT with ``rng`` when None; unscaled when both are None) and at
    least MIN_THICKNESS thick when rescaled."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) < 4:
        raise ObjectSetError(f"{name}: not a 3-D mesh with at least 4 vertices")
    hull = mesh.convex_hull
    if hull.volume <= 0:
        raise ObjectSetError(f"{name}: the mesh is flat (its convex hull has no volume)")
    if extent is None and rng is not None:
        extent = float(rng.uniform(*TABLETOP_EXTENT))
    hull = hull.copy()
    if extent is not None:
        hull.apply_scale(extent / float(max(hull.extents[:2])))
        _thicken(hull)
    hull.apply_translation(-hull.center_mass)
    volume = float(hull.volume)
    mass = float(np.clip(DENSITY * volume, *MASS_RANGE))
    inertia_tensor = hull.moment_inertia * (mass / volume)  # trimesh uses density 1: scale to our mass
    moments, axes = np.linalg.eigh(inertia_tensor)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    return ObjectModel(name, np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int32), mass, moments, axes)


def union_mesh(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """The meshes as one mesh of several shells (trimesh's concatenate, typed)."""
    union = trimesh.util.concatenate(meshes)
    if not isinstance(union, trimesh.Trimesh):
        raise ObjectSetError(f"cannot join {len(meshes)} meshes into one")
    return union


def model_from_parts(name: str, parts: list[trimesh.Trimesh], density: float, mass_range: tuple[float, float], friction: float) -> ObjectModel:
    """An object made of convex ``parts`` (metres, any common frame), recentred on their joint
    centre of mass; mass is ``density`` (kg/m^3) times the parts' volume, clipped to
    ``mass_range``. One part gives a convex object with no ``parts``."""
    hulls = [p.convex_hull for p in parts]
    if len(hulls) > MAX_PARTS:
        raise ObjectSetError(f"{name}: {len(hulls)} convex parts, at most {MAX_PARTS} (pybullet's limit per compound shape)")
    if not hulls or any(h.volume <= 0 for h in hulls):
        raise ObjectSetError(f"{name}: every part must be a solid with volume")
    # The parts' volume integrals add (trimesh sums them over a mesh of several shells); pieces
    # are built to touch, not overlap, so nothing is counted twice.
    union = union_mesh(hulls)
    volume = float(union.volume)
    centre = np.asarray(union.center_mass)
    mass = float(np.clip(density * volume, *mass_range))
    union.apply_translation(-centre)
    moments, axes = np.linalg.eigh(union.moment_inertia * (mass / volume))
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    hull = union.convex_hull
    pieces = tuple(np.asarray(h.vertices, dtype=np.float64) - centre for h in hulls) if len(hulls) > 1 else ()
    return ObjectModel(name, np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int32), mass, moments, axes, pieces, friction)


def _thicken(hull: trimesh.Trimesh) -> None:
    """Stretch ``hull`` in place along each thin direction (principal and coordinate axes)
    until its width there is at least MIN_THICKNESS."""
    for _ in range(2):
        centred = hull.vertices - hull.vertices.mean(axis=0)
        directions = np.vstack([np.linalg.svd(centred, full_matrices=False)[2], np.eye(3)])
        for direction in directions:
            span = float(np.ptp(hull.vertices @ direction))
            if span < MIN_THICKNESS:
                stretch = np.eye(4)
                stretch[:3, :3] = np.eye(3) + (MIN_THICKNESS / span - 1.0) * np.outer(direction, direction)
                hull.apply_transform(stretch)


# A pure function of (kind, index) over a finite library: memoised so that every ObjectSet and
# case naming an object shares one model (building a hull costs milliseconds, a scene dozens).
@functools.cache
def procedural_model(kind: str, index: int) -> ObjectModel:
    """The procedural shape ``kind`` number ``index``; the same pair always gives the same shape."""
    if kind not in PROCEDURAL_KINDS:
        raise ValueError(f"procedural kind must be one of {PROCEDURAL_KINDS}, got {kind!r}")
    rng = np.random.default_rng([PROCEDURAL_KINDS.index(kind), index])
    if kind == "box":
        mesh = trimesh.creation.box(extents=(rng.uniform(0.03, 0.07), rng.uniform(0.03, 0.06), rng.uniform(0.02, 0.06)))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.015, 0.03), height=rng.uniform(0.03, 0.06), sections=24)
    else:
        radii = rng.uniform([0.015, 0.015, 0.012], [0.035, 0.03, 0.03])
        directions = rng.normal(size=(24, 3))
        points = directions / np.linalg.norm(directions, axis=1, keepdims=True) * radii * rng.uniform(0.7, 1.0, size=(24, 1))
        mesh = trimesh.Trimesh(vertices=points).convex_hull
    return model_from_mesh(f"{kind}/{index}", mesh)


def load_mesh_file(path: Path) -> trimesh.Trimesh:
    """A mesh from an .obj / .stl file, or the first mesh a .urdf's collision (else visual)
    geometry names, with the URDF's scale applied. Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ObjectSetError(f"object file not found: {path}")
    if path.suffix.lower() == ".urdf":
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as exc:
            raise ObjectSetError(f"{path}: broken URDF ({exc})") from None
        element = root.find(".//collision/geometry/mesh")
        if element is None:  # (an Element with no children is falsy, so no `or` here)
            element = root.find(".//visual/geometry/mesh")
        filename = None if element is None else element.get("filename")
        if element is None or not filename:
            raise ObjectSetError(f"{path}: the URDF names no mesh file")
        mesh = load_mesh_file(path.parent / filename.replace("package://", ""))
        scale = [float(s) for s in element.get("scale", "1 1 1").split()]
        mesh.apply_scale(scale if len(scale) == 3 else scale[0])
        return mesh
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for bad files
        raise ObjectSetError(f"{path}: cannot read the mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) < 4:
        raise ObjectSetError(f"{path}: the file holds no 3-D mesh")
    return loaded


def split_of(index: int) -> str:
    """The fixed split rule: index 4 modulo 5 is unseen."""
    return "unseen" if index % 5 == 4 else "seen"


@dataclass(frozen=True, eq=False)
class ObjectSet:
    """A named collection of objects, built lazily (meshes load when first used).

    Attributes:
        name: e.g. ``"unseen"``.
        names: the object names, in a fixed order.
        loaders: one callable per name that builds its :class:`ObjectModel`.
    """

    name: str
    names: tuple[str, ...]
    loaders: tuple[Callable[[], ObjectModel], ...] = field(repr=False)
    # The models this set has built, by index: a mesh loads once per set (a new set reads the
    # files again, so an edited mesh is picked up). Not part of the value.
    _built: dict[int, ObjectModel] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.names) == 0:
            raise ObjectSetError(f"object set {self.name!r} is empty")
        if len(self.names) != len(self.loaders):
            raise ValueError("names and loaders differ in length")

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def model(self, i: int) -> ObjectModel:
        """The i-th model, built on first use (the embedded library's are also shared by every
        set naming them: their builders are memoised, being pure functions of the name)."""
        if i not in self._built:
            self._built[i] = self.loaders[i]()
        return self._built[i]

    def sample(self, rng: np.random.Generator, n: int) -> list[ObjectModel]:
        """``n`` distinct models drawn uniformly (with replacement only when the set is smaller)."""
        picks = rng.choice(len(self), size=n, replace=n > len(self))
        return [self.model(int(i)) for i in picks]

    @classmethod
    def default(cls, split: str = "unseen") -> ObjectSet:
        """The embedded library's ``"seen"``, ``"unseen"`` or ``"all"`` objects."""
        if split not in ("seen", "unseen", "all"):
            raise ValueError(f"split must be 'seen', 'unseen' or 'all', got {split!r}")
        names: list[str] = []
        loaders: list[Callable[[], ObjectModel]] = []
        for index in range(RANDOM_URDF_COUNT):
            if index not in BROKEN_RANDOM_URDFS and split in ("all", split_of(index)):
                names.append(f"random_urdfs/{index:03d}")
                loaders.append(functools.partial(_random_urdf_model, index))
        for kind in PROCEDURAL_KINDS:
            for index in range(PROCEDURAL_PER_KIND):
                if split in ("all", split_of(index)):
                    names.append(f"{kind}/{index}")
                    loaders.append(functools.partial(procedural_model, kind, index))
        return cls(split, tuple(names), tuple(loaders))

    @classmethod
    def procedural(cls, split: str = "unseen") -> ObjectSet:
        """Only the procedural shapes of a split (fast to build; used by tests)."""
        full = cls.default(split)
        keep = [i for i, n in enumerate(full.names) if not n.startswith("random_urdfs/")]
        return cls(f"procedural-{split}", tuple(full.names[i] for i in keep), tuple(full.loaders[i] for i in keep))

    @classmethod
    def from_folder(cls, path: str | os.PathLike[str], extent: tuple[float, float] = TABLETOP_EXTENT, name: str | None = None) -> ObjectSet:
        """Every .obj, .stl and .urdf file under ``path`` (a .urdf's own mesh file is not listed
        twice), each rescaled to a largest horizontal extent in ``extent`` metres drawn from
        its file name. Files load when first used; a broken one raises :class:`ObjectSetError`
        naming it. ``check()`` loads them all at once."""
        root = Path(path)
        if not root.is_dir():
            raise ObjectSetError(f"object folder not found: {root}")
        files = sorted(p for p in root.rglob("*") if p.suffix.lower() in MESH_SUFFIXES)
        referenced = set()
        for urdf in (f for f in files if f.suffix.lower() == ".urdf"):
            try:
                for mesh in ET.parse(urdf).getroot().iter("mesh"):
                    filename = mesh.get("filename")
                    if filename:
                        referenced.add((urdf.parent / filename).resolve())
            except ET.ParseError:
                pass  # reported when the file loads
        files = [f for f in files if f.resolve() not in referenced]
        if not files:
            raise ObjectSetError(f"no .obj, .stl or .urdf files under {root}")
        names = tuple(str(f.relative_to(root)) for f in files)
        loaders = tuple(functools.partial(_folder_model, f, n, extent) for f, n in zip(files, names))
        return cls(name or root.name, names, loaders)

    def check(self) -> None:
        """Load every model now (raises ObjectSetError for the first broken file)."""
        for i in range(len(self)):
            self.model(i)


def library_model(name: str) -> ObjectModel:
    """An embedded compact-library object by name (``random_urdfs/017``, ``box/12``), cached
    (household objects: :func:`unveiler.sim.household.household_model_by_name`)."""
    kind, _, index = name.partition("/")
    if kind == "random_urdfs" and index.isdigit() and int(index) < RANDOM_URDF_COUNT:
        return _random_urdf_model(int(index))
    if kind in PROCEDURAL_KINDS and index.isdigit():
        return procedural_model(kind, int(index))
    raise ObjectSetError(f"unknown object {name!r}: not in the embedded library")


@functools.cache  # a pure function of the packaged mesh's index, as procedural_model
def _random_urdf_model(index: int) -> ObjectModel:
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "random_urdfs" / f"{index:03d}" / f"{index:03d}.obj"
    return model_from_mesh(f"random_urdfs/{index:03d}", load_mesh_file(path), rng=np.random.default_rng([7, index]))


def _folder_model(path: Path, name: str, extent: tuple[float, float]) -> ObjectModel:
    rng = np.random.default_rng(list(name.encode()))
    return model_from_mesh(name, load_mesh_file(path), extent=float(rng.uniform(*extent)))


def footprint_radius(model: ObjectModel) -> float:
    """Largest horizontal distance of the hull from its centre of mass, metres."""
    return float(math.sqrt((model.vertices[:, :2] ** 2).sum(axis=1).max()))
