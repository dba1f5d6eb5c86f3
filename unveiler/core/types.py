"""The core value types of DESIGN section 4: frozen dataclasses validated on construction.

Arrays handed to these types are copied and made read-only, so a value that validated once
cannot change afterwards, through it or through the caller's arrays (the copies cost well under
a millisecond for a 100 x 100 heightmap and a dozen masks).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from unveiler.core.geometry import (
    DEFAULT_BOUNDS,
    DEFAULT_PIXEL_SIZE,
    N_ROTATIONS,
    ROTATION_STEP,
    Workspace,
    angle_bin,
    angle_difference,
)

_T = TypeVar("_T")

HEIGHT_TOLERANCE_M = 0.01
"""How far below the table top (metres) an observed height may lie: depth noise and a table
plane fitted a few millimetres off; anything lower is not a height above the table."""
MAX_HEIGHT_M = 2.0
"""The highest plausible height above the table top (metres) when the bounds' z range is lower
(a heightmap cell holds the highest point above it, and stacked objects may rise above the
workspace's z range); a larger value is a unit error (millimetres) or garbage."""


class ObservationError(ValueError):
    """An observation (or another core value) is malformed; the message names the field."""


class Outcome(str, enum.Enum):
    """What one manipulation step ended in."""

    TARGET_RETRIEVED = "target_retrieved"
    OBSTACLE_REMOVED = "obstacle_removed"
    WRONG_OBJECT_REMOVED = "wrong_object_removed"
    GRASP_MISSED = "grasp_missed"
    MULTI_OBJECT_GRASP = "multi_object_grasp"
    SLIPPED = "slipped"
    COLLISION = "collision"
    TARGET_LOST = "target_lost"
    NO_VALID_ACTION = "no_valid_action"
    SIM_FAULT = "sim_fault"

    @property
    def removed_an_object(self) -> bool:
        """True when exactly one object left the scene in the gripper."""
        return self in (Outcome.TARGET_RETRIEVED, Outcome.OBSTACLE_REMOVED, Outcome.WRONG_OBJECT_REMOVED)


def _readonly(array: np.ndarray) -> np.ndarray:
    frozen = np.array(array, copy=True)
    frozen.flags.writeable = False
    return frozen


def _as_array(value: Any, name: str, dtype: Any, error: type[Exception] = ObservationError, exact: bool = False) -> np.ndarray:
    """Array of ``value`` cast to ``dtype`` (or required to have it when ``exact``); raises
    ``error`` naming ``name`` when that is impossible."""
    if isinstance(value, (str, bytes)) or value is None:
        raise error(f"{name} must be an array, got {type(value).__name__}")
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be an array: {exc}") from None
    if array.dtype == object or array.dtype.kind in "USVMm":
        raise error(f"{name} must be numeric, got dtype {array.dtype}")
    if exact:
        if array.dtype != np.dtype(dtype):
            raise error(f"{name} must have dtype {np.dtype(dtype)}, got {array.dtype} (convert with .astype)")
        return array
    if array.dtype.kind == "c":
        raise error(f"{name} must be real, got dtype {array.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values become inf and are rejected later
        return array.astype(dtype, copy=False)


def _check_heights(heights: np.ndarray, name: str, highest: float) -> None:
    """Raise ObservationError unless every height (metres above the table top) lies in
    [-HEIGHT_TOLERANCE_M, ``highest``]."""
    low, high = float(heights.min()), float(heights.max())
    if low < -HEIGHT_TOLERANCE_M:
        count = int(np.count_nonzero(heights < -HEIGHT_TOLERANCE_M))
        raise ObservationError(
            f"{name} has {count} cells below the table top (lowest {low:.4g} m; at most {HEIGHT_TOLERANCE_M} m below is sensor noise): "
            "heights are metres above the table top"
        )
    if high > highest:
        count = int(np.count_nonzero(heights > highest))
        raise ObservationError(f"{name} has {count} cells above {highest:g} m (highest {high:.4g} m): heights are metres above the table top, not millimetres")


def _finite_scalar(value: Any, name: str, error: type[Exception] = ObservationError) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise error(f"{name} must be a real number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise error(f"{name} must be finite, got {number}")
    return number


def _int_scalar(value: Any, name: str, error: type[Exception] = ObservationError) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise error(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class Observation:
    """What a selector and an executor see at one decision step.

    Attributes:
        heightmap: (H, W) float32, height above the table top in metres, heightmap frame
            (DESIGN section 3). Finite everywhere, from a real (bool, integer or float) dtype,
            and within [-HEIGHT_TOLERANCE_M, max(MAX_HEIGHT_M, the bounds' z range)]
            (-0.01 m to 2 m by default): depth noise just below the table is kept, a height in
            millimetres or below the table is an error.
        masks: (N, H, W) bool, one mask per visible object in the segmenter's order, N >= 1.
            Every mask has at least one pixel no other mask claims.
        target_reference: (h, w) float32 top-down depth crop (heights in metres) of the target
            seen alone: what the user asks for. Checked like ``heightmap``.
        target_prior_px: (row, col) float, approximate target location inside the heightmap
            (always given; where the target was last seen or is believed to be).
        target_index: index into ``masks`` of the target, or None when it is not visible.
        color: optional (H, W, 3) uint8 colour map aligned with the heightmap.
        pixel_size: metres per heightmap cell.
        bounds: (3, 2) workspace bounds in metres; ``heightmap`` must cover them exactly.
        unknown: optional (H, W) bool, True where no camera saw the cell (an occlusion
            shadow, a part of the workspace out of view); None (the default) when every cell
            was observed. An array without a True cell is stored as None. Unknown cells keep a
            height in ``heightmap``, a fill chosen by whoever made the observation (the RGB-D
            path: the tallest observed cell bordering the unseen region,
            :func:`unveiler.perception.rgbd.heightmap_from_frames`), so that a component that
            reads heights alone sees them as possibly occupied; no mask covers an unknown cell,
            and the executors never put a finger down on one
            (:mod:`unveiler.executors.footprints`).

    Values derived from the observation alone that several components need at one decision
    (perception's rotated heightmap) are computed once and kept with it: :meth:`memo`.
    """

    heightmap: np.ndarray
    masks: np.ndarray
    target_reference: np.ndarray
    target_prior_px: tuple[float, float]
    target_index: int | None = None
    color: np.ndarray | None = None
    pixel_size: float = DEFAULT_PIXEL_SIZE
    bounds: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_BOUNDS, dtype=np.float64))
    unknown: np.ndarray | None = None
    # Not part of the value: no argument, not compared, not shown; a copy made with
    # dataclasses.replace starts with an empty one.
    _memo: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        heightmap = _as_array(self.heightmap, "heightmap", np.float32)
        if heightmap.ndim != 2 or heightmap.size == 0:
            raise ObservationError(f"heightmap must be a non-empty (H, W) array, got shape {heightmap.shape}")
        if not np.all(np.isfinite(heightmap)):
            raise ObservationError(f"heightmap has {int(np.count_nonzero(~np.isfinite(heightmap)))} NaN or infinite cells")
        h, w = heightmap.shape

        pixel_size = _finite_scalar(self.pixel_size, "pixel_size")
        if pixel_size <= 0:
            raise ObservationError(f"pixel_size must be positive, got {pixel_size}")
        try:
            workspace = Workspace(bounds=self.bounds, pixel_size=pixel_size)
        except (ValueError, TypeError) as exc:
            raise ObservationError(f"bounds: {exc}") from None
        if workspace.shape != (h, w):
            raise ObservationError(
                f"heightmap shape {heightmap.shape} does not cover bounds {workspace.bounds[:2].tolist()} "
                f"at pixel_size {pixel_size} m, which give {workspace.shape}"
            )
        highest = max(MAX_HEIGHT_M, float(workspace.bounds[2, 1] - workspace.bounds[2, 0]))
        _check_heights(heightmap, "heightmap", highest)

        masks = _as_array(self.masks, "masks", np.bool_, exact=True)
        if masks.ndim != 3 or masks.shape[1:] != (h, w):
            raise ObservationError(f"masks must have shape (N, {h}, {w}), got {masks.shape}")
        if masks.shape[0] == 0:
            raise ObservationError("masks must hold at least one object (N >= 1), got N = 0")
        areas = masks.reshape(masks.shape[0], -1).sum(axis=1)
        if np.any(areas == 0):
            raise ObservationError(f"masks {np.flatnonzero(areas == 0).tolist()} are empty")
        claims = masks.sum(axis=0)
        own = (masks & (claims == 1)).reshape(masks.shape[0], -1).any(axis=1)
        if not np.all(own):
            raise ObservationError(f"masks {np.flatnonzero(~own).tolist()} overlap other masks everywhere (no pixel of their own)")

        unknown = self.unknown
        if unknown is not None:
            unknown = _as_array(unknown, "unknown", np.bool_, exact=True)
            if unknown.shape != (h, w):
                raise ObservationError(f"unknown must have the heightmap's shape ({h}, {w}), got {unknown.shape}")
            covering = (masks & unknown).reshape(masks.shape[0], -1).any(axis=1)
            if np.any(covering):
                raise ObservationError(
                    f"masks {np.flatnonzero(covering).tolist()} cover unknown cells: a mask holds only cells a camera saw (clear them with masks & ~unknown)"
                )
            # No unknown cell is the same observation as None: one representation, so that
            # every component's None path (the simulator's) covers it too.
            unknown = _readonly(unknown) if unknown.any() else None

        reference = _as_array(self.target_reference, "target_reference", np.float32)
        if reference.ndim != 2 or reference.size == 0:
            raise ObservationError(f"target_reference must be a non-empty (h, w) depth crop, got shape {reference.shape}")
        if not np.all(np.isfinite(reference)):
            raise ObservationError("target_reference has NaN or infinite values")
        _check_heights(reference, "target_reference", highest)

        prior = _as_array(self.target_prior_px, "target_prior_px", np.float64)
        if prior.shape != (2,):
            raise ObservationError(f"target_prior_px must be a (row, col) pair, got shape {prior.shape}")
        if not np.all(np.isfinite(prior)):
            raise ObservationError(f"target_prior_px must be finite, got {prior.tolist()}")
        if not (0 <= prior[0] < h and 0 <= prior[1] < w):
            raise ObservationError(f"target_prior_px {prior.tolist()} lies outside the ({h}, {w}) heightmap")

        target = self.target_index
        if target is not None:
            target = _int_scalar(target, "target_index")
            if not 0 <= target < masks.shape[0]:
                raise ObservationError(f"target_index {target} is out of range for N = {masks.shape[0]} masks")

        color = self.color
        if color is not None:
            color = _as_array(color, "color", np.uint8, exact=True)
            if color.shape != (h, w, 3):
                raise ObservationError(f"color must have shape ({h}, {w}, 3), got {color.shape}")
            color = _readonly(color)

        object.__setattr__(self, "heightmap", _readonly(heightmap))
        object.__setattr__(self, "masks", _readonly(masks))
        object.__setattr__(self, "target_reference", _readonly(reference))
        object.__setattr__(self, "target_prior_px", (float(prior[0]), float(prior[1])))
        object.__setattr__(self, "target_index", target)
        object.__setattr__(self, "color", color)
        object.__setattr__(self, "unknown", unknown)
        object.__setattr__(self, "pixel_size", pixel_size)
        object.__setattr__(self, "bounds", workspace.bounds)
        object.__setattr__(self, "_workspace", workspace)

    def __eq__(self, other: object) -> bool:
        """Value equality (arrays compared element-wise): two renders of the same state are equal."""
        if not isinstance(other, Observation):
            return NotImplemented
        arrays = ("heightmap", "masks", "target_reference", "bounds")
        return (
            all(np.array_equal(getattr(self, a), getattr(other, a)) for a in arrays)
            and (self.color is None) == (other.color is None)
            and (self.color is None or other.color is None or np.array_equal(self.color, other.color))
            and (self.unknown is None) == (other.unknown is None)
            and (self.unknown is None or other.unknown is None or np.array_equal(self.unknown, other.unknown))
            and (self.target_prior_px, self.target_index, self.pixel_size) == (other.target_prior_px, other.target_index, other.pixel_size)
        )

    __hash__ = None  # type: ignore[assignment]  # a value type holding arrays: not hashable

    def memo(self, key: str, build: Callable[[], _T]) -> _T:
        """``build()``, computed on the first call with ``key`` and kept with this observation.

        For values derived from the observation alone that several components read at one
        decision (e.g. ``unveiler.perception.rotation.rotated_scene``): the observation cannot
        change, so a kept value never goes stale. Keys name their owner, e.g.
        ``"perception.rotated_scene"``.
        """
        if key not in self._memo:
            self._memo[key] = build()
        value: _T = self._memo[key]
        return value

    def __getstate__(self) -> dict[str, Any]:
        """Pickled and copied without the memo: it is a cache, rebuilt where it is needed."""
        return {**self.__dict__, "_memo": {}}

    def check_index(self, index: Any) -> int:
        """``index`` as an int if it names a visible object, else ValueError (for executors)."""
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)) or not 0 <= index < self.n_objects:
            raise ValueError(f"object index must be an integer in [0, {self.n_objects}), got {index!r}")
        return int(index)

    @property
    def n_objects(self) -> int:
        """Number of visible objects N."""
        return int(self.masks.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """Heightmap shape (H, W)."""
        h, w = self.heightmap.shape
        return int(h), int(w)

    @property
    def target_visible(self) -> bool:
        return self.target_index is not None

    @property
    def workspace(self) -> Workspace:
        """The :class:`Workspace` these bounds and pixel size define."""
        workspace: Workspace = self._workspace  # type: ignore[attr-defined]  # set in __post_init__ (frozen)
        return workspace


class SelectionError(ValueError):
    """A Selection is malformed (probabilities, index or scores)."""


SUM_SLACK = 1e-12
"""How far from 1 a :class:`Selection`'s probabilities may sum and be kept as given. Dividing
by a sum that is 1 within rounding moves values by an ulp, and the rounding of the sum depends
on the CPU's vector width (numpy's pairwise sum), so a record read back from its JSON would not
be the record that was written; the slack keeps such sums as they are."""


@dataclass(frozen=True, eq=False)
class Selection:
    """A selector's answer: a distribution over the N visible objects and the chosen one.

    Attributes:
        probs: (N,) float64, non-negative, summing to 1 (within 1e-6; renormalised where the
            sum is off by more than :data:`SUM_SLACK`).
        index: the object to remove next, in [0, N).
        scores: optional (N,) float64 per-object scores (their meaning is the selector's; see its
            docstring). NaN is not allowed; +-inf is (e.g. an excluded object).
        info: JSON-serialisable extras (the rule that fired, temperatures, ...).
    """

    probs: np.ndarray
    index: int
    scores: np.ndarray | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        probs = _as_array(self.probs, "Selection.probs", np.float64, SelectionError)
        if probs.ndim != 1 or probs.size == 0:
            raise SelectionError(f"Selection.probs must be a non-empty (N,) vector, got shape {probs.shape}")
        if not np.all(np.isfinite(probs)) or np.any(probs < 0):
            raise SelectionError(f"Selection.probs must be finite and non-negative, got {probs.tolist()}")
        total = float(probs.sum())
        if abs(total - 1.0) > 1e-6:
            raise SelectionError(f"Selection.probs must sum to 1, got {total}")
        if abs(total - 1.0) > SUM_SLACK:
            probs = probs / total
        index = _int_scalar(self.index, "Selection.index", SelectionError)
        if not 0 <= index < probs.size:
            raise SelectionError(f"Selection.index {index} is out of range for N = {probs.size}")
        scores = self.scores
        if scores is not None:
            scores = _as_array(scores, "Selection.scores", np.float64, SelectionError)
            if scores.shape != probs.shape:
                raise SelectionError(f"Selection.scores must have shape {probs.shape}, got {scores.shape}")
            if np.any(np.isnan(scores)):
                raise SelectionError("Selection.scores must not contain NaN")
            scores = _readonly(scores)
        object.__setattr__(self, "probs", _readonly(probs))
        object.__setattr__(self, "index", index)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "info", dict(self.info))


class ActionError(ValueError):
    """A PushGrasp or ExecutionPlan is malformed."""


@dataclass(frozen=True)
class PushGrasp:
    """One push-grasp: descend at ``position``, push along ``angle`` with ``aperture`` held, close, lift.

    Attributes:
        position: (x, y) in metres, world frame: where the gripper centre descends.
        angle: push direction in radians, counter-clockwise from +x, wrapped to [0, 2 pi).
        aperture: gap between the inner finger faces during the push, metres.
        pixel: (row, col) of ``position`` in the heightmap, when the planner worked on one.
        rotation_bin: the bin (0..15) ``angle`` belongs to; must lie within half a bin of it.
    """

    position: tuple[float, float]
    angle: float
    aperture: float
    pixel: tuple[int, int] | None = None
    rotation_bin: int | None = None

    def __post_init__(self) -> None:
        position = _as_array(self.position, "PushGrasp.position", np.float64, ActionError)
        if position.shape != (2,) or not np.all(np.isfinite(position)):
            raise ActionError(f"PushGrasp.position must be a finite (x, y) pair, got {np.asarray(self.position).tolist()}")
        angle = _finite_scalar(self.angle, "PushGrasp.angle", ActionError) % (2.0 * math.pi)
        aperture = _finite_scalar(self.aperture, "PushGrasp.aperture", ActionError)
        if aperture <= 0:
            raise ActionError(f"PushGrasp.aperture must be positive metres, got {aperture}")
        pixel = self.pixel
        if pixel is not None:
            if len(pixel) != 2:
                raise ActionError(f"PushGrasp.pixel must be a (row, col) pair, got {pixel!r}")
            pixel = (_int_scalar(pixel[0], "PushGrasp.pixel[0]", ActionError), _int_scalar(pixel[1], "PushGrasp.pixel[1]", ActionError))
        rotation_bin = self.rotation_bin
        if rotation_bin is not None:
            rotation_bin = _int_scalar(rotation_bin, "PushGrasp.rotation_bin", ActionError)
            if not 0 <= rotation_bin < N_ROTATIONS:
                raise ActionError(f"PushGrasp.rotation_bin must be in [0, {N_ROTATIONS}), got {rotation_bin}")
            if abs(angle_difference(angle, rotation_bin * ROTATION_STEP)) > ROTATION_STEP / 2 + 1e-9:
                raise ActionError(f"PushGrasp.angle {angle:.4f} rad is not in rotation_bin {rotation_bin}")
        object.__setattr__(self, "position", (float(position[0]), float(position[1])))
        object.__setattr__(self, "angle", angle)
        object.__setattr__(self, "aperture", aperture)
        object.__setattr__(self, "pixel", pixel)
        object.__setattr__(self, "rotation_bin", rotation_bin)

    def to_array(self) -> np.ndarray:
        """(4,) float64 [x, y, angle, aperture]: the environment's action vector."""
        return np.array([self.position[0], self.position[1], self.angle, self.aperture], dtype=np.float64)

    @classmethod
    def from_array(cls, action: np.ndarray, workspace: Workspace | None = None) -> PushGrasp:
        """PushGrasp from a [x, y, angle, aperture] vector; the bin is the angle's nearest, and
        the pixel is filled in when ``workspace`` is given."""
        a = _as_array(action, "action", np.float64, ActionError)
        if a.shape != (4,):
            raise ActionError(f"action must be a (4,) vector [x, y, angle, aperture], got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ActionError(f"action must be finite, got {a.tolist()}")
        pixel = None
        if workspace is not None:
            r, c = workspace.world_to_pixel(a[:2])
            pixel = (int(r), int(c))
        return cls(position=(a[0], a[1]), angle=a[2], aperture=a[3], pixel=pixel, rotation_bin=angle_bin(a[2]))


@dataclass(frozen=True, eq=False)
class ExecutionPlan:
    """An executor's answer for one object.

    Attributes:
        grasp: the chosen push-grasp, or None when the object has no valid one
            (the step's outcome is then ``Outcome.NO_VALID_ACTION``).
        score_maps: optional (16, H, W) float32 logits over (rotation bin, start pixel) in the
            heightmap frame; pi_exec(a | s, i) = softmax over all 16*H*W entries. -inf marks an
            infeasible action; NaN is not allowed.
        info: JSON-serialisable extras (why no action was found, candidate counts, ...).
    """

    grasp: PushGrasp | None
    score_maps: np.ndarray | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.grasp is not None and not isinstance(self.grasp, PushGrasp):
            raise ActionError(f"ExecutionPlan.grasp must be a PushGrasp or None, got {type(self.grasp).__name__}")
        maps = self.score_maps
        if maps is not None:
            maps = _as_array(maps, "ExecutionPlan.score_maps", np.float32, ActionError)
            if maps.ndim != 3 or maps.shape[0] != N_ROTATIONS:
                raise ActionError(f"ExecutionPlan.score_maps must have shape ({N_ROTATIONS}, H, W), got {maps.shape}")
            if np.any(np.isnan(maps)) or np.any(maps == np.inf):
                raise ActionError("ExecutionPlan.score_maps must not contain NaN or +inf")
            maps = _readonly(maps)
        object.__setattr__(self, "score_maps", maps)
        object.__setattr__(self, "info", dict(self.info))

    @property
    def is_valid(self) -> bool:
        """True when the plan holds a push-grasp to execute."""
        return self.grasp is not None

    @classmethod
    def no_valid_action(cls, reason: str, score_maps: np.ndarray | None = None, **info: Any) -> ExecutionPlan:
        """A plan saying the object has no valid push-grasp, and why."""
        return cls(grasp=None, score_maps=score_maps, info={"reason": reason, **info})


@dataclass(frozen=True)
class Timings:
    """Wall time of one decision, in seconds."""

    selector_s: float
    executor_s: float

    @property
    def total_s(self) -> float:
        return self.selector_s + self.executor_s


@dataclass(frozen=True, eq=False)
class Decision:
    """What :class:`~unveiler.core.policy.FactorisedPolicy` decides at one step."""

    selection: Selection
    plan: ExecutionPlan
    timings: Timings

    @property
    def grasp(self) -> PushGrasp | None:
        return self.plan.grasp
