"""Segmentation of a heightmap into object masks without learned weights, behind a protocol a
learned model can implement, and the mask precision and recall that measure a segmenter.

:class:`DepthSegmenter` (the paper's real-robot path needs masks from a camera, not from a
simulator):

1. table-plane removal: cells higher than ``min_height`` above the table are foreground (the
   heightmap is already height above the calibrated table plane);
2. seeds: foreground cells whose height differs from every 4-neighbour's by less than
   ``edge_step`` (a stacked or leaning object meets its neighbour at a height jump), and, with
   colour, away from colour edges (Canny), eroded by ``seed_erosion_px``; each 4-connected
   group of seeds is one object;
3. a marker watershed (OpenCV's) on the height image grows the seeds over the rest of the
   foreground, so every foreground cell joins the object it is most continuous with; the
   watershed's boundary cells go to a neighbouring object;
4. objects smaller than ``min_area_px`` cells are dropped.

Two objects of the same height pressed flush together, with no colour edge between them, stay
one mask: that is the merge error the simulator's ``MaskDegradation`` models.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from unveiler.perception.camera import PerceptionError
from unveiler.perception.heightmap import FusedHeightmap


@runtime_checkable
class Segmenter(Protocol):
    """Masks from a heightmap: ``segment(heightmap (H, W) metres, color (H, W, 3) uint8 or
    None) -> (N, H, W) bool``, non-overlapping, in any order."""

    def segment(self, heightmap: np.ndarray, color: np.ndarray | None = None) -> np.ndarray: ...


def height_jumps(heightmap: np.ndarray) -> np.ndarray:
    """(H, W) largest absolute difference to a 4-neighbour (edge cells compare with
    themselves), in the image's units: metres for a heightmap or a depth image."""
    padded = np.pad(heightmap, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    jumps: np.ndarray = np.max(
        [np.abs(centre - padded[:-2, 1:-1]), np.abs(centre - padded[2:, 1:-1]), np.abs(centre - padded[1:-1, :-2]), np.abs(centre - padded[1:-1, 2:])], axis=0
    )
    return jumps


@dataclass(frozen=True)
class DepthSegmenter:
    """Foreground, seeds between height jumps, watershed (module docstring).

    Attributes:
        min_height: metres above the table that count as an object.
        edge_step: metres of height jump between neighbouring cells that separate objects.
        seed_erosion_px: erosion of the seeds, so that thin bridges do not join two objects.
        min_area_px: the smallest object kept, in cells.
        color_edges: with colour, Canny edges also separate seeds. Off by default: the
            embedded objects' textures put edges inside objects (on the first 8 shipped evaluation
            scenes of 2-6 partial and of 9-12 full, edge_step 0.012 m: recall 0.53 and 0.43
            with them, 0.76 and 0.89 without).
        max_height: metres mapped to white in the watershed's height image.

    The defaults were chosen on 10 rendered tuning scenes (validation seeds, seen objects,
    9-12 objects, full occlusion; ``runs/tuning-cases`` of ``unveiler make-cases --split val
    --object-set seen``): edge_step 0.006 / 0.01 / 0.015 / 0.025 m with erosion 1 gave
    precision 0.92 / 0.92 / 0.89 / 0.92 and recall 0.81 / 0.90 / 0.88 / 0.84; erosion 0 and 2
    at 0.01 m gave 0.95 / 0.88 and 0.94 / 0.57.
    """

    min_height: float = 0.008
    edge_step: float = 0.010
    seed_erosion_px: int = 1
    min_area_px: int = 12
    color_edges: bool = False
    max_height: float = 0.30

    def __post_init__(self) -> None:
        for name in ("min_height", "edge_step", "max_height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DepthSegmenter.{name} must be positive metres, got {getattr(self, name)}")
        for name in ("seed_erosion_px", "min_area_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"DepthSegmenter.{name} must be >= 0, got {getattr(self, name)}")

    def segment(self, heightmap: np.ndarray, color: np.ndarray | None = None) -> np.ndarray:
        heights = np.asarray(heightmap, dtype=np.float32)
        if heights.ndim != 2:
            raise PerceptionError(f"heightmap must be (H, W), got {heights.shape}")
        if not np.all(np.isfinite(heights)):
            raise PerceptionError("heightmap has NaN or infinite cells")
        foreground = heights > self.min_height
        seeds = foreground & (height_jumps(heights) < self.edge_step)
        if color is not None and self.color_edges:
            color = np.asarray(color)
            if color.shape != (*heights.shape, 3) or color.dtype != np.uint8:
                raise PerceptionError(f"color must be {(*heights.shape, 3)} uint8, got {color.shape} {color.dtype}")
            edges = cv2.Canny(cv2.cvtColor(color, cv2.COLOR_RGB2GRAY), 60, 150) > 0
            seeds &= ~cv2.dilate(edges.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)
        if self.seed_erosion_px:
            kernel = np.ones((2 * self.seed_erosion_px + 1,) * 2, np.uint8)
            seeds = cv2.erode(seeds.astype(np.uint8), kernel).astype(bool)
        count, seed_labels = cv2.connectedComponents(seeds.astype(np.uint8), connectivity=4)
        if count <= 1:
            return np.zeros((0, *heights.shape), dtype=bool)
        # Markers: 1 = the table, 2.. = seeds, 0 = foreground still to assign.
        markers = np.where(seed_labels > 0, seed_labels + 1, np.where(foreground, 0, 1)).astype(np.int32)
        grey = np.rint(np.clip(heights / self.max_height, 0, 1) * 255).astype(np.uint8)
        labels = cv2.watershed(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), markers)
        # Boundary cells (-1) join the largest-numbered neighbouring object (any neighbour will
        # do: they are one cell wide), unless they are table.
        grown = cv2.dilate(np.where(labels > 1, labels, 0).astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
        labels = np.where((labels == -1) & foreground, grown, labels)
        masks = np.stack([(labels == k) & foreground for k in range(2, count + 1)])
        kept: np.ndarray = masks[masks.sum(axis=(1, 2)) >= max(self.min_area_px, 1)]
        return kept


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, B) intersection over union of every mask of ``a`` (A, H, W) with every one of ``b``."""
    a = np.asarray(a, bool).reshape(len(a), -1).astype(np.float32)
    b = np.asarray(b, bool).reshape(len(b), -1).astype(np.float32)
    inter = a @ b.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    iou: np.ndarray = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return iou


def mask_precision_recall(predicted: np.ndarray, truth: np.ndarray, iou_threshold: float = 0.5) -> dict[str, float]:
    """Match predicted to true masks one to one (Hungarian, on IoU) and count a match when its
    IoU reaches ``iou_threshold``. Returns true positives, precision (matches / predicted),
    recall (matches / true) and the mean IoU of the matches."""
    predicted, truth = np.asarray(predicted, bool), np.asarray(truth, bool)
    if predicted.ndim != 3 or truth.ndim != 3 or predicted.shape[1:] != truth.shape[1:]:
        raise PerceptionError(f"masks must be (N, H, W) with one H, W, got {predicted.shape} and {truth.shape}")
    if len(predicted) == 0 or len(truth) == 0:
        return {
            "true_positives": 0,
            "predicted": len(predicted),
            "true": len(truth),
            "precision": float(len(predicted) == 0),
            "recall": float(len(truth) == 0),
            "mean_iou": float("nan"),
        }
    iou = mask_iou(predicted, truth)
    rows, cols = linear_sum_assignment(-iou)
    matched = iou[rows, cols] >= iou_threshold
    tp = int(matched.sum())
    return {
        "true_positives": tp,
        "predicted": len(predicted),
        "true": len(truth),
        "precision": tp / len(predicted),
        "recall": tp / len(truth),
        "mean_iou": float(iou[rows, cols][matched].mean()) if tp else float("nan"),
    }


SEGMENTERS = ("learned", "depth")
"""Names :func:`make_segmenter` builds: the learned segmenter
(:class:`~unveiler.perception.learned_segmenter.LearnedSegmenter`, shipped weights) and the
classical :class:`DepthSegmenter`."""
DEFAULT_SEGMENTER = "learned"
"""What a real-camera pipeline segments with unless told otherwise (``RGBDPlanner``, the
simulator's ``masks="segmenter"``)."""


def make_segmenter(name: str = DEFAULT_SEGMENTER, **options: object) -> Segmenter:
    """A segmenter by name (:data:`SEGMENTERS`) with its constructor ``options``; an unknown
    name is a ValueError that lists the known ones."""
    if name == "depth":
        return DepthSegmenter(**options)  # type: ignore[arg-type]
    if name == "learned":
        from unveiler.perception.learned_segmenter import LearnedSegmenter  # torch: only when asked for

        return LearnedSegmenter(**options)  # type: ignore[arg-type]
    raise ValueError(f"unknown segmenter {name!r}; known: {', '.join(SEGMENTERS)}")


MASK_SOURCES = ("true", "segmenter", *SEGMENTERS)
"""Where a simulated observation's masks can come from (``ClutterEnv(masks=)``, ``unveiler eval
--masks``): ``"true"`` the simulator's, ``"segmenter"`` :data:`DEFAULT_SEGMENTER`, or a named
segmenter."""


RUNTIME_FIELDS = ("config", "threads", "allow_random")
"""A segmenter dataclass's fields that are not settings of its masks: the network built from its
weights, torch's thread count, the test-only random initialisation."""


def segmenter_settings(segmenter: Segmenter) -> dict[str, Any]:
    """A segmenter's settings for a report: a dataclass's fields (a learned one's weights by
    their metadata's training command and validation scores rather than its network)."""
    if not is_dataclass(segmenter):
        return {"type": type(segmenter).__name__}
    settings = {f.name: getattr(segmenter, f.name) for f in fields(segmenter) if f.name not in RUNTIME_FIELDS}
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in settings.items()}
    metadata = getattr(segmenter, "metadata", None)
    if isinstance(metadata, dict):
        settings["trained_by"] = metadata.get("train_command")
        settings["validation"] = metadata.get("val")
    return {"type": type(segmenter).__name__, **settings}


def mask_source_weights(name: str) -> str | None:
    """The sha256 (hex) of the weights a mask source's masks come from: the shipped learned
    segmenter's for ``"learned"`` (and ``"segmenter"`` while that is :data:`DEFAULT_SEGMENTER`),
    None for ``"true"`` and ``"depth"``, whose masks come from code alone. Evaluation records
    keep it (``info["segmenter_sha256"]``), so that a record played with other weights is not
    taken for a job after the segmenter is retrained."""
    check_mask_source(name)
    if (DEFAULT_SEGMENTER if name == "segmenter" else name) != "learned":
        return None
    from importlib import resources

    from unveiler.perception.learned_segmenter import SHIPPED_WEIGHTS  # torch: only for the learned one

    path = Path(str(resources.files("unveiler.assets") / "weights" / SHIPPED_WEIGHTS))
    try:
        status = path.stat()
    except OSError:
        return None  # no weights: building the segmenter fails and names the file
    return _file_sha256(str(path), status.st_mtime_ns, status.st_size)


def mask_source_settings(name: str) -> dict[str, Any] | None:
    """What decides a mask source's masks and target besides a learned segmenter's weights
    (:func:`mask_source_weights`): ``{"segmenter": its post-processing defaults, "matcher":
    the :class:`~unveiler.perception.target_matching.TargetMatcher`'s settings}`` (``ClutterEnv``
    builds both with their defaults), None for ``"true"``, the simulator's masks and target.
    Evaluation records keep them (``info["perception"]``), so that a record segmented or matched
    with other settings is not taken for a job after a default changed."""
    check_mask_source(name)
    if name == "true":
        return None
    from dataclasses import MISSING, asdict

    from unveiler.perception.target_matching import TargetMatcher

    kind = DEFAULT_SEGMENTER if name == "segmenter" else name
    if kind == "learned":
        from unveiler.perception.learned_segmenter import LearnedSegmenter  # torch: only for the learned one

        segmenter_class: type = LearnedSegmenter
    else:
        segmenter_class = DepthSegmenter
    skipped = ("weights", *RUNTIME_FIELDS)  # the weights are keyed by their sha256
    defaults = {f.name: f.default for f in fields(segmenter_class) if f.name not in skipped and f.default is not MISSING}
    return {"segmenter": {"type": segmenter_class.__name__, **defaults}, "matcher": asdict(TargetMatcher())}


# Keyed by modification time and size as well as the path, so a file rewritten in place
# (a retrained segmenter copied over the shipped one) is hashed again.
@functools.cache
def _file_sha256(path: str, mtime_ns: int, size: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_mask_source(name: str) -> str:
    """``name`` when it is one of :data:`MASK_SOURCES`, else a ValueError listing them."""
    if name not in MASK_SOURCES:
        raise ValueError(f"mask source must be one of {', '.join(MASK_SOURCES)}, got {name!r}")
    return name


def segment_observed(segmenter: Segmenter, heightmap: np.ndarray, color: np.ndarray | None, unknown: np.ndarray | None) -> np.ndarray:
    """``segmenter``'s (N, H, W) masks of a heightmap with cells no camera saw (``unknown``,
    (H, W) bool, or None), which no mask may cover: a segmenter that takes ``unknown`` is
    given it, any other has those cells cut from its masks; masks left empty are dropped."""
    if unknown is None:
        return np.asarray(segmenter.segment(heightmap, color), dtype=bool)
    if "unknown" in inspect.signature(segmenter.segment).parameters:
        masks = segmenter.segment(heightmap, color, unknown=unknown)  # type: ignore[call-arg]
    else:
        masks = segmenter.segment(heightmap, color)
    masks = np.asarray(masks, dtype=bool) & ~np.asarray(unknown, dtype=bool)[None]
    kept: np.ndarray = masks[masks.any(axis=(1, 2))] if masks.ndim == 3 else masks
    return kept


def segmentation_input(heightmap: np.ndarray, observed: np.ndarray, close_radius: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """What a segmenter reads of a fused heightmap ((H, W) metres, 0 where no point fell) and
    its observed cells ((H, W) bool): the heights with the narrow sampling gaps filled and the
    cells no camera saw at the table's height (a shadow between two objects joins neither),
    and those unknown cells ((H, W) bool; :func:`~unveiler.perception.heightmap.unseen_regions`,
    :func:`~unveiler.perception.heightmap.fill_unseen`). The learned segmenter is trained on
    exactly this."""
    from unveiler.perception.heightmap import fill_unseen, unseen_regions

    observed = np.asarray(observed, dtype=bool)
    unknown = unseen_regions(observed, close_radius)
    heights = np.where(unknown, np.float32(0.0), fill_unseen(heightmap, observed, unknown)).astype(np.float32)
    return heights, unknown


def segment_fused(segmenter: Segmenter, fused: FusedHeightmap, with_color: bool = True) -> np.ndarray:
    """(N, H, W) masks of a fused heightmap (one or several cameras): the segmenter on
    :func:`segmentation_input` (an :class:`~unveiler.perception.rgbd.RGBDHeightmap`'s own
    ``filled`` and ``unknown`` when it has them) and the colour when ``with_color``; no mask
    covers an unknown cell (:func:`segment_observed`)."""
    unknown = getattr(fused, "unknown", None)
    filled = getattr(fused, "filled", None)
    if unknown is None or filled is None:
        heights, unknown = segmentation_input(fused.heightmap, fused.observed)
    else:
        heights = np.where(unknown, np.float32(0.0), filled).astype(np.float32)
    return segment_observed(segmenter, heights, fused.color if with_color else None, unknown)
