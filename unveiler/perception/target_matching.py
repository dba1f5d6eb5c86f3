"""Which mask is the target: matching the target reference against a segmenter's masks.

On a real robot nothing labels the target; the task gives its reference (a top-down depth crop
of it alone) and roughly where it is (``target_prior_px``: where it was last seen). Each mask
gets a score in [0, 1], the product of three agreements:

- height: the mask's top height against the reference's, ``exp(-|dh| / height_tolerance)``
  (an object lying on a hidden target is taller than the target by its own thickness); the
  top is the 90th percentile of the cells' heights, since a segmenter's mask can take in a few
  cells of a taller neighbour's side;
- size: the mask's area against the reference's footprint; a partly covered target shows less
  than its footprint, so only a mask larger than the footprint by more than ``area_slack``
  loses score, ``exp(-(ratio - 1 - area_slack) / area_slack)``;
- place: the share of the mask inside the reference's footprint pasted at the prior (dilated
  by ``prior_slack_px`` for an inexact prior), squared: the visible part of the target lies
  inside its footprint, a neighbour or an occluder mostly outside it.

The best mask is the target when its score reaches ``min_score``; otherwise the target is taken
to be hidden (None). :class:`TargetTracker` carries the prior from step to step: after a match
it moves to the matched mask's centroid, so the target is followed as objects are removed
around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from unveiler.perception.camera import PerceptionError
from unveiler.perception.crops import paste_reference
from unveiler.perception.masks import mask_centroids

TOP_PERCENTILE = 90


@dataclass(frozen=True)
class TargetMatcher:
    """Scores masks against the target reference (module docstring).

    Attributes:
        height_tolerance: metres of height difference that cost a factor e.
        area_slack: the fraction by which a mask may exceed the reference's footprint for free.
        prior_slack_px: dilation of the placed footprint, heightmap pixels.
        min_score: the least score that counts as the target being visible.
        footprint_height: reference cells above this many metres are its footprint.

    Chosen on 30 rendered tuning scenes (``runs/tuning-cases``: validation seeds, seen objects,
    15 each of 9-12 objects partial and full, the simulator's masks): height tolerance 0.005 /
    0.01 / 0.02 m with a 3-pixel slack and min_score 0.2 found the target (or its absence)
    in 87 / 93 / 100 % of the partial and 87 / 100 / 100 % of the full scenes; a Gaussian
    distance-to-prior term in place of the footprint share got at best 93 / 67 % (sigma 5 px,
    min_score 0.3). With the 90th-percentile top instead of the tallest cell: 100 / 100 % on the
    simulator's masks, 60 / 73 % on the depth segmenter's (the max gave far less there).
    """

    height_tolerance: float = 0.02
    area_slack: float = 0.3
    prior_slack_px: int = 3
    min_score: float = 0.3
    footprint_height: float = 0.005

    def scores(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]) -> np.ndarray:
        """(N,) scores in [0, 1] of the masks ((N, H, W) bool over the (H, W) heightmap)."""
        heightmap, masks, reference = np.asarray(heightmap, np.float32), np.asarray(masks), np.asarray(reference, np.float32)
        if masks.ndim != 3 or masks.shape[1:] != heightmap.shape or masks.dtype != np.bool_:
            raise PerceptionError(f"masks must be bool (N, {heightmap.shape[0]}, {heightmap.shape[1]}), got {masks.shape} {masks.dtype}")
        footprint = reference > self.footprint_height
        if reference.ndim != 2 or not footprint.any():
            raise PerceptionError(f"the target reference must be an (h, w) depth crop with cells above {self.footprint_height} m, got shape {reference.shape}")
        if len(masks) == 0:
            return np.zeros(0)
        ref_height, ref_area = float(np.percentile(reference[footprint], TOP_PERCENTILE)), float(footprint.sum())
        placed = paste_reference(reference, heightmap.shape, prior_px) > self.footprint_height
        if self.prior_slack_px:
            placed = cv2.dilate(placed.astype(np.uint8), np.ones((2 * self.prior_slack_px + 1,) * 2, np.uint8)).astype(bool)
        out = np.empty(len(masks))
        for i, mask in enumerate(masks):
            if not mask.any():
                out[i] = 0.0
                continue
            height = np.exp(-abs(float(np.percentile(heightmap[mask], TOP_PERCENTILE)) - ref_height) / self.height_tolerance)
            excess = mask.sum() / ref_area - 1.0 - self.area_slack
            size = np.exp(-max(excess, 0.0) / self.area_slack)
            place = float((mask & placed).sum() / mask.sum()) ** 2
            out[i] = height * size * place
        return out

    def match(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]) -> int | None:
        """The target's mask index, or None when no mask scores ``min_score`` (hidden)."""
        scores = self.scores(heightmap, masks, reference, prior_px)
        if len(scores) == 0 or scores.max() < self.min_score:
            return None
        return int(np.argmax(scores))


@dataclass
class TargetTracker:
    """Matches the target step after step, moving the prior to each match's centroid.

    Args:
        prior_px: (row, col) where the target is at the start (the task's hint).
        matcher: the scoring (defaults as :class:`TargetMatcher`).
    """

    prior_px: tuple[float, float]
    matcher: TargetMatcher = field(default_factory=TargetMatcher)

    def update(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray) -> int | None:
        """The target's index among ``masks`` this step (None: hidden; the prior stays)."""
        index = self.matcher.match(heightmap, masks, reference, self.prior_px)
        if index is not None:
            r, c = mask_centroids(masks[index : index + 1])[0]
            self.prior_px = (float(r), float(c))
        return index
