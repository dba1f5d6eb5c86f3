"""Which mask is the target: matching the target reference against a segmenter's masks.

On a real robot nothing labels the target; the task gives its reference (a top-down depth crop
of it alone) and roughly where it is (``target_prior_px``: where it was last seen). Each mask
gets a score in [0, 1], the product of three agreements:

- height: the mask's top height against the reference's, ``exp(-|dh| / tolerance)`` with the
  tolerance ``height_tolerance`` or ``height_tolerance_rel`` times the reference's top, whichever
  is larger (an object lying on a hidden target is taller than the target by its own
  thickness; a tall target whose top is hidden shows its side lower down); the top is the 90th
  percentile of the cells' heights, since a segmenter's mask can take in a few cells of a
  taller neighbour's side;
- size: the mask's area against the reference's footprint; a partly covered target shows less
  than its footprint, so only a mask larger than the footprint by more than ``area_slack``
  loses score, ``exp(-(ratio - 1 - area_slack) / area_slack)``;
- place: the share of the mask inside the reference's footprint pasted at the prior (dilated
  by ``prior_slack_px`` for an inexact prior), squared: the visible part of the target lies
  inside its footprint, a neighbour or an occluder mostly outside it.

The best mask is the target when its score reaches ``min_score``; otherwise the target is taken
to be hidden (None). :class:`TargetTracker` carries the prior from step to step: after a match
it moves to the matched region's centroid, so the target is followed as objects are removed
around it.

Split and merged masks (:meth:`TargetMatcher.match_pieces`)
-----------------------------------------------------------
A segmenter may cut the target into pieces, or join it to a touching neighbour. The score above
cannot see either: every piece of a split target scores as well as the whole (a partly covered
target shows less than its footprint, so a small mask is not penalised), and a merged mask is
too large and mostly outside the footprint. ``match_pieces`` adds one more measurement, cell
agreement: a cell agrees with the reference when its height is within ``cell_tolerance`` of the
reference's height at that cell, with the reference pasted at the prior shifted by up to
``prior_slack_px`` (the shift that agrees best with the region being scored). The target's
uncovered top agrees cell by cell; an object lying on the hidden target is taller than the
reference there by its own thickness, and a neighbour lies outside the footprint, so neither
does. A region's coverage is its agreeing cells over the footprint's area (at most 1).

The rules, in order:

1. Candidates are the single masks and the unions of 2 to ``max_pieces`` masks that are
   connected through adjacency (touching after a dilation by ``adjacency_px``), among the
   ``piece_candidates`` masks with the highest score that touch the dilated footprint. Two
   masks that both touch a third one standing over the footprint higher than the reference's
   top (its 90th-percentile height there above the top by ``cell_tolerance``) are adjacent
   too: an object lying across the target cuts it into pieces that do not touch. Each
   candidate region is scored as above and ranked by ``score * coverage ** coverage_power``:
   of two regions that look alike, the one that explains more of the reference wins.
2. A union is the target (``kind="pieces"``) when its rank beats every single mask's by the
   factor ``1 + piece_margin`` and its own score reaches ``min_score``; otherwise the best single
   mask is the target (``kind="mask"``) when its score reaches ``min_score``. Adding a neighbour
   or an occluder to the target's pieces costs the union score (place, height), so a union only
   wins on coverage when its pieces are all the target's.
3. When neither reaches ``min_score``, a merged mask is looked for (``kind="part"``): each mask's
   part is its largest connected set of agreeing cells (closed by one pixel within the mask),
   scored as a region. A part is the target when its score reaches ``part_min_score``, its coverage
   reaches ``part_min_coverage``, it has ``part_min_area_px`` cells and it fills at least
   ``part_min_purity`` of the mask's cells inside the footprint (at the part's shift). An object
   lying on a hidden target fails the coverage and the purity: its cells over the footprint are
   taller than the reference by its thickness, so few agree, and those that do (where it slopes
   down past the target's height) are a small share of it, unless its rim is wide: a rim that
   fills more than ``part_min_purity`` of it over the footprint is taken for the target's top
   (the default is low because a partly hidden target seen at a slant fills as little). An
   object thinner than ``cell_tolerance`` lying flat on the target cannot be told from the
   target's top this way.
4. The same test on the cells above the table (``footprint_height``) that no mask holds finds a
   target the segmenter dropped (``kind="unmasked"``, e.g. a small uncovered sliver whose seeds
   eroded away), and on all cells above the table at once finds a target whose visible cells the
   segmenter shared out among several neighbours (``kind="part"`` with several ``pieces``: the
   masks it takes cells from). A partly hidden target seen at a slant shows a sliver between
   its occluders, and a segmenter grows such a sliver into whichever occluders' seeds reach it
   first. Of the parts that pass 3 and 4, the best ranked is the target.
5. When none of these finds the target, it may lie in another rest pose than its reference
   shows (``kind="pose"``): knocked over by a push, or put down otherwise than it was scanned.
   Its top height and footprint then change together, so rules 1-4, which read the reference as
   it stands, reject it. What a rest pose keeps is the object's extent: the sorted triple of its
   footprint's two sides (the minimum-area rectangle) and its top height is the same triple of
   the object's box in any pose that rests on a face of it (:func:`region_extent`). Each mask of
   at least ``part_min_area_px`` cells whose centroid lies within half the reference's largest
   extent (plus ``prior_slack_px``) of the prior scores ``exp(-sum |log(d_i / D_i)| /
   pose_tolerance)`` of its triple ``d`` against the reference's ``D``; the best is the target
   when it reaches ``pose_min_score``. An object lying on a hidden target fails it, its top
   raised by the target under it; so does a target only partly in view, which shows less than
   its extent.
6. Otherwise the target is hidden (``kind="hidden"``).

Rules 3 and 4 run only when no mask or union reaches ``min_score``: a part that competed with a
right mask could cut the target's own edge cells off it as another object; rule 5 only when
they find nothing either, since an extent is a weaker hint than the reference's own heights.

:func:`apply_match` turns a :class:`TargetMatch` into masks that downstream code (a selector and
an executor that take ``Observation.masks`` and ``target_index``) can use: the pieces fused into
one mask (:func:`merge_pieces`), merged masks cut into the target's part and the rest
(:func:`carve_part`), an unmasked target appended as a mask.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import cv2
import numpy as np

from unveiler.core.geometry import DEFAULT_PIXEL_SIZE
from unveiler.perception.camera import PerceptionError
from unveiler.perception.crops import paste_reference
from unveiler.perception.masks import mask_centroids

TOP_PERCENTILE = 90
MATCH_KINDS = ("mask", "pieces", "part", "unmasked", "pose", "hidden")


@dataclass(frozen=True)
class TargetMatch:
    """What :meth:`TargetMatcher.match_pieces` found (module docstring, "Split and merged masks").

    Attributes:
        index: the input mask that is or contains the target (for pieces, the piece with the
            highest score); None while the target is hidden or when no mask holds it
            (``"unmasked"``).
        pieces: the input masks whose union is the target, ascending: ``(index,)`` for one mask
            or a part of one, 2 to ``max_pieces`` indices for a split target, the masks a part
            takes cells from (one or more), ``()`` when ``index`` is None.
        score: the score in [0, 1] of ``region`` (0 while hidden).
        coverage: the share of the reference's footprint that the region's agreeing cells cover.
        kind: ``"mask"``, ``"pieces"``, ``"part"`` (the target is ``region``, a part of the
            masks ``pieces`` that the segmenter merged with neighbours; it may also take cells
            that no mask holds), ``"unmasked"`` (``region``:
            cells above the table that no mask holds), ``"pose"`` (mask ``index``, whose extent
            matches the reference's in another rest pose; ``score`` is that agreement) or
            ``"hidden"``.
        region: (H, W) bool, the target's cells (the mask, the pieces' union or the part); None
            while hidden.
    """

    index: int | None
    pieces: tuple[int, ...]
    score: float
    coverage: float = 0.0
    kind: str = "mask"
    region: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in MATCH_KINDS:
            raise ValueError(f"TargetMatch.kind must be one of {MATCH_KINDS}, got {self.kind!r}")
        if (self.region is None) != (self.kind == "hidden"):
            raise ValueError(
                f"TargetMatch: a region goes with every kind but 'hidden', got kind {self.kind!r} with region {'set' if self.region is not None else 'None'}"
            )
        if (self.index is None) != (self.kind in ("hidden", "unmasked")) or (self.index is None) != (len(self.pieces) == 0):
            raise ValueError(
                f"TargetMatch: kinds 'hidden' and 'unmasked' have no index and no pieces, the others both; got index {self.index}, pieces {self.pieces}, kind {self.kind!r}"
            )
        if self.index is not None and self.index not in self.pieces:
            raise ValueError(f"TargetMatch.index {self.index} must be one of the pieces {self.pieces}")
        if (self.kind == "pieces" and len(self.pieces) < 2) or (self.kind not in ("pieces", "part") and len(self.pieces) > 1):
            raise ValueError(
                f"TargetMatch: kind 'pieces' needs two or more pieces, and only 'pieces' and 'part' may have several; got kind {self.kind!r} with pieces {self.pieces}"
            )

    @property
    def visible(self) -> bool:
        """Whether the target was found (every kind but ``"hidden"``)."""
        return self.kind != "hidden"


@dataclass(frozen=True)
class _Reference:
    """The reference laid out for one heightmap: the footprint's area and top height, the placed
    (dilated) footprint, and per prior shift the footprint and its agreeing cells over the window
    of the heightmap that any shift of the footprint reaches."""

    top: float
    area: float
    extent: np.ndarray  # (3,) the footprint's two sides and the top height, metres, ascending
    placed: np.ndarray  # (H, W) bool: the footprint at the prior, dilated by prior_slack_px
    window: tuple[slice, slice]
    inside: np.ndarray  # (S, h, w) bool over the window: the undilated footprint, per shift
    agree: np.ndarray  # (S, h, w) bool over the window: footprint cells within cell_tolerance

    def counts(self, region: np.ndarray) -> np.ndarray:
        """(S,) agreeing cells of an (H, W) bool region, per shift."""
        cells = region[self.window].reshape(-1).astype(np.float32)
        return self.agree.reshape(len(self.agree), -1).astype(np.float32) @ cells if cells.any() else np.zeros(len(self.agree), np.float32)

    def full(self, maps: np.ndarray, k: int) -> np.ndarray:
        """Shift ``k`` of a windowed (S, h, w) map, in the (H, W) frame."""
        out = np.zeros(self.placed.shape, dtype=bool)
        out[self.window] = maps[k]
        return out


@dataclass(frozen=True)
class TargetMatcher:
    """Scores masks against the target reference (module docstring).

    Attributes:
        height_tolerance: metres of height difference that cost a factor e (at least).
        height_tolerance_rel: the same as a share of the reference's top height; the larger
            of the two applies, so that the tolerance grows with the object.
        area_slack: the fraction by which a mask may exceed the reference's footprint for free.
        prior_slack_px: dilation of the placed footprint, heightmap pixels; also the largest
            shift of the reference tried for cell agreement.
        min_score: the least score that counts as the target being visible.
        footprint_height: reference cells above this many metres are its footprint.
        cell_tolerance: metres within which a cell's height agrees with the reference's.
        max_pieces: the most masks a split target is rebuilt from (1 turns unions off).
        piece_candidates: how many of the best-scoring masks near the prior unions are made of.
        adjacency_px: masks touching after a dilation by this many pixels are neighbours.
        bridge_pieces: two masks that both touch one standing over the footprint higher than
            the reference's top are neighbours too (rule 1); False: only touching ones.
        piece_margin: a union's rank must beat every single mask's by the factor 1 + this.
        coverage_power: the exponent of coverage in the rank ``score * coverage ** power``.
        part_min_coverage: the least coverage of a merged mask's part (0 < x <= 1).
        part_min_purity: the least share of a merged mask's cells inside the footprint that
            its part must fill (None turns rules 3 and 4 off).
        part_min_area_px: the fewest cells a part may have.
        part_min_score: the least score of a part (rules 3 and 4), at least ``min_score``: a
            part is cut out of masks the segmenter drew otherwise, a weaker hypothesis than a
            mask, so it must agree better.
        pose_min_score: the least extent agreement of a target in another rest pose (rule 5;
            None turns it off).
        pose_tolerance: the summed |log ratio| of the sorted extents that costs a factor e.
        pixel_size: the heightmap's cell edge in metres (the reference's too), for extents.

    Chosen on 30 rendered tuning scenes (``runs/tuning-cases``: validation seeds, seen objects,
    15 each of 9-12 objects partial and full, the simulator's masks): height tolerance 0.005 /
    0.01 / 0.02 m with a 3-pixel slack and min_score 0.2 found the target (or its absence)
    in 87 / 93 / 100 % of the partial and 87 / 100 / 100 % of the full scenes; a Gaussian
    distance-to-prior term in place of the footprint share got at best 93 / 67 % (sigma 5 px,
    min_score 0.3). With the 90th-percentile top instead of the tallest cell: 100 / 100 % on the
    simulator's masks, 60 / 73 % on the depth segmenter's (the max gave far less there).

    The split and merge settings were chosen on other rendered tuning scenes (validation seeds,
    seen objects, ``unveiler make-cases --split val --object-set seen``: the first 30 of 9-12
    objects partial and full each), on the depth segmenter's masks and on the simulator's
    masks degraded by ``unveiler.sim.observe.degrade_masks`` (split 0.5, merge 0.5, both 0.25;
    three draws), scoring ``apply_match``'s target mask right at IoU 0.5 with the true one (or
    none while hidden). Mean over those 8 rows, one setting changed at a time from the
    defaults (97.2 %): cell_tolerance 0.003 / 0.0075 / 0.01 m gave 94.9 / 95.8 / 95.1 %;
    coverage_power 0 (rank by score alone) 91.8 %, 0.25 and 1 the same as 0.5; part_min_purity 0 /
    0.5 / 0.7 gave 97.5 / 94.6 / 90.0 % (0.3 is kept as the guard against an object lying on a
    hidden target; no hidden target was named at any setting); part_min_coverage 0.3 gave
    94.7 % (0.1 and 0.15 the same as 0.2); piece_margin, max_pieces 2, adjacency_px 1 and 3 and
    part_min_area_px 4 and 12 changed nothing. Parts competing with a mask that reaches
    min_score gained 1 to 3 scenes in 90 but replaced a right mask in 5 of the 31 depth-segmenter
    scenes, in one cutting 21 of the target's own cells off as another object, so rules 3 and 4
    wait until nothing else reaches min_score.

    The part settings were chosen again for oblique cameras, with the part over all cells above
    the table (rule 4, several pieces) added, on 240 exported tuning scenes (``unveiler
    export-scenes --cases <make-cases --split val --object-set seen> --conditions 9-12-partial
    9-12-full --per-condition 40 --views top oblique-45 oblique-30-d1.0``: validation seeds,
    seen objects), on the learned and the depth segmenters' masks, scored as above. Of the
    targets a partial-occlusion scene showed and no mask found, most had 11-47 cells in view
    (at most a third of the footprint), often shared out among two or three occluders' masks,
    so that no single mask's part reached a coverage of 0.2 or a purity of 0.3. On the learned
    segmenter's masks (top-down, 45 and 30 degrees; partial / full): before, 92.5 / 100, 70.0 /
    87.5 and 72.5 / 75.0 %; the part over all cells with the old settings 95.0 / 100, 80.0 /
    85.0, 75.0 / 75.0 %; with part_min_coverage 0.1 and part_min_purity 0.15 100 / 100, 92.5 /
    85.0, 82.5 / 75.0 % (coverage 0.08 and 0.12, purity 0.1, the same within one scene); and
    part_min_score 0.5 (0.4, 0.6 and 0.7: 87.5, 90.0 and 90.0 % at 45 degrees, full) took back
    the two hidden targets that 0.3 named (an object of the target's height lying beside its
    footprint): 100 / 100, 92.5 / 90.0, 82.5 / 75.0 %. On the depth segmenter's masks 90.0 /
    100, 72.5 / 90.0, 72.5 / 75.0 % became 92.5 / 100, 80.0 / 90.0, 77.5 / 75.0 %; on the
    degraded simulator masks above (split, merge, both; 30 scenes of each tuning condition,
    three draws) 100 / 95.6 / 98.9 % (partial) and 100 / 97.8 / 97.8 % (full) became 100 / 100 /
    100 % and 100 / 97.8 / 97.8 %. What is still missed at a slant is mostly a sliver: at full
    occlusion every missed target showed 4-7 cells (the truth keeps an instance of 4 cells, the
    segmenters drop masks under 8, and ``part_min_area_px`` 6 named hidden targets).

    Pieces joined through an object lying across the target (rule 1) came after the small
    seeds of the learned segmenter, on the same tuning scenes: on its masks 100 / 100, 92.5 /
    90.0, 82.5 / 75.0 % became 100 / 100, 95.0 / 90.0, 85.0 / 75.0 %; on the depth segmenter's
    45-degree partial scenes 80.0 -> 82.5 %, no other row moved; on the degraded simulator masks
    (seeded draws) nothing changed.

    The relative height tolerance came from scale, not from a sweep: 2 cm was chosen on compact
    objects of 4-8 cm, and a fifth of the reference's top keeps exactly that up to 10 cm tall
    (no compact case's reference reaches 8 cm), while a 20 cm household object gets 4 cm. A
    tall target whose top is hidden shows its side to an oblique camera 3-5 cm below its top,
    which 2 cm rejected. Checked for harm on household tuning scenes (validation seeds, seen
    objects: 30 rendered cases each of 9-12 partial and full on the simulator's masks, 118
    exported views on the learned segmenter's): nothing changed there.

    Rule 5 (a target in another rest pose) was chosen on tuning data only (validation seeds,
    seen objects), the learned segmenter's masks, pose_min_score 0.5, taking the largest
    pose_tolerance under which no tuning row fell (``unveiler segmentation-report --segmenters
    learned --matcher-opt pose_tolerance=T``, or ``pose_min_score=None`` for the rule off, with
    ``--scene-dirs runs/scenes-tune``, ``--scene-dirs runs/scenes-tune-household``, and ``--cases
    data/tuning-compact --conditions 9-12-partial 9-12-full --scenes 60 --knock-over-target``).
    On the 240 exported compact views (upright targets: a rule that can only add namings, so
    only harm shows) 0.5 and 0.7 changed nothing and 1.0 named a wrong mask in four scenes
    (three rows fell by 2.5 points). With the compact targets knocked over, partial / full:
    62.7 / 73.3 % off, 67.8 / 78.3, 72.9 / 78.3 and 79.7 / 78.3 % with 0.5 / 0.7 / 1.0. On the
    118 exported household views, 45 degrees and top-down partial: 90.0 and 93.3 % off, 93.3 and
    93.3 with 0.5, 96.7 and 96.7 % with 0.7 and 1.0, the full rows unchanged. An extent tells
    household objects apart far better than compact ones of 4-8 cm, and most knocked-over
    compact targets it misses are named wrongly by rules 1-4 rather than left hidden. Measured
    once after, on evaluation data, it also names a hidden target's neighbour in a few
    full-occlusion scenes (1-2 per row of 20-60; ``reports/perception/README.md``).
    """

    height_tolerance: float = 0.02
    height_tolerance_rel: float = 0.2
    area_slack: float = 0.3
    prior_slack_px: int = 3
    min_score: float = 0.3
    footprint_height: float = 0.005
    cell_tolerance: float = 0.005
    max_pieces: int = 3
    piece_candidates: int = 6
    adjacency_px: int = 2
    bridge_pieces: bool = True
    piece_margin: float = 0.1
    coverage_power: float = 0.5
    part_min_coverage: float = 0.1
    part_min_purity: float | None = 0.15
    part_min_area_px: int = 8
    part_min_score: float = 0.5
    pose_min_score: float | None = 0.5
    pose_tolerance: float = 0.7
    pixel_size: float = DEFAULT_PIXEL_SIZE

    def __post_init__(self) -> None:
        for name in ("height_tolerance", "area_slack", "cell_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TargetMatcher.{name} must be positive, got {getattr(self, name)}")
        for name in ("height_tolerance_rel", "prior_slack_px", "adjacency_px", "piece_margin", "coverage_power"):
            if getattr(self, name) < 0:
                raise ValueError(f"TargetMatcher.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_pieces < 1 or self.piece_candidates < 1:
            raise ValueError(f"TargetMatcher.max_pieces and piece_candidates must be >= 1, got {self.max_pieces} and {self.piece_candidates}")
        if not 0 < self.part_min_coverage <= 1:
            raise ValueError(f"TargetMatcher.part_min_coverage must be in (0, 1], got {self.part_min_coverage}")
        if self.part_min_purity is not None and not 0 <= self.part_min_purity <= 1:
            raise ValueError(f"TargetMatcher.part_min_purity must be in [0, 1] or None, got {self.part_min_purity}")
        if not 0 <= self.part_min_score <= 1:
            raise ValueError(f"TargetMatcher.part_min_score must be in [0, 1], got {self.part_min_score}")
        if self.pose_min_score is not None and not 0 < self.pose_min_score <= 1:
            raise ValueError(f"TargetMatcher.pose_min_score must be in (0, 1] or None, got {self.pose_min_score}")
        for name in ("pose_tolerance", "pixel_size"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TargetMatcher.{name} must be positive, got {getattr(self, name)}")

    # -- the single-mask score -------------------------------------------------------------------

    def _check(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        heightmap, masks, reference = np.asarray(heightmap, np.float32), np.asarray(masks), np.asarray(reference, np.float32)
        if heightmap.ndim != 2:
            raise PerceptionError(f"heightmap must be (H, W), got {heightmap.shape}")
        if masks.ndim != 3 or masks.shape[1:] != heightmap.shape or masks.dtype != np.bool_:
            raise PerceptionError(f"masks must be bool (N, {heightmap.shape[0]}, {heightmap.shape[1]}), got {masks.shape} {masks.dtype}")
        footprint = reference > self.footprint_height
        if reference.ndim != 2 or not footprint.any():
            raise PerceptionError(f"the target reference must be an (h, w) depth crop with cells above {self.footprint_height} m, got shape {reference.shape}")
        return heightmap, masks, reference, footprint

    def _placed(self, reference: np.ndarray, shape: tuple[int, int], prior_px: tuple[float, float]) -> np.ndarray:
        placed = paste_reference(reference, shape, prior_px) > self.footprint_height
        if self.prior_slack_px:
            placed = cv2.dilate(placed.astype(np.uint8), np.ones((2 * self.prior_slack_px + 1,) * 2, np.uint8)).astype(bool)
        return placed

    def _region_score(self, heightmap: np.ndarray, region: np.ndarray, ref_top: float, ref_area: float, placed: np.ndarray) -> float:
        """The product score (module docstring) of one (H, W) bool region; 0 when it is empty."""
        area = int(region.sum())
        if area == 0:
            return 0.0
        tolerance = max(self.height_tolerance, self.height_tolerance_rel * ref_top)
        height = np.exp(-abs(float(np.percentile(heightmap[region], TOP_PERCENTILE)) - ref_top) / tolerance)
        excess = area / ref_area - 1.0 - self.area_slack
        size = np.exp(-max(excess, 0.0) / self.area_slack)
        place = float((region & placed).sum() / area) ** 2
        return float(height * size * place)

    def scores(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]) -> np.ndarray:
        """(N,) scores in [0, 1] of the masks ((N, H, W) bool over the (H, W) heightmap)."""
        heightmap, masks, reference, footprint = self._check(heightmap, masks, reference)
        if len(masks) == 0:
            return np.zeros(0)
        ref_top, ref_area = float(np.percentile(reference[footprint], TOP_PERCENTILE)), float(footprint.sum())
        placed = self._placed(reference, heightmap.shape, prior_px)
        return np.array([self._region_score(heightmap, mask, ref_top, ref_area, placed) for mask in masks])

    def match(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]) -> int | None:
        """The target's mask index, or None when no mask scores ``min_score`` (hidden)."""
        scores = self.scores(heightmap, masks, reference, prior_px)
        if len(scores) == 0 or scores.max() < self.min_score:
            return None
        return int(np.argmax(scores))

    # -- split and merged masks --------------------------------------------------------------------

    def _reference(self, heightmap: np.ndarray, reference: np.ndarray, footprint: np.ndarray, prior_px: tuple[float, float]) -> _Reference:
        s = self.prior_slack_px
        h, w = heightmap.shape
        # One paste into a frame padded by the slack; each shift is a window of it.
        padded = paste_reference(reference, (h + 2 * s, w + 2 * s), (float(prior_px[0]) + s, float(prior_px[1]) + s))
        shifted = np.stack([padded[s - dr : s - dr + h, s - dc : s - dc + w] for dr in range(-s, s + 1) for dc in range(-s, s + 1)])
        reached: np.ndarray = np.any(shifted > self.footprint_height, axis=0)
        rows, cols = np.flatnonzero(reached.any(axis=1)), np.flatnonzero(reached.any(axis=0))
        window = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)) if len(rows) else (slice(0, 0), slice(0, 0))
        shifted = shifted[:, window[0], window[1]]
        inside = shifted > self.footprint_height
        agree = inside & (np.abs(heightmap[window][None] - shifted) <= self.cell_tolerance)
        top = float(np.percentile(reference[footprint], TOP_PERCENTILE))
        extent = region_extent(footprint, reference, self.pixel_size)
        return _Reference(top, float(footprint.sum()), extent, self._placed(reference, heightmap.shape, prior_px), window, inside, agree)

    def _coverage(self, ref: _Reference, region: np.ndarray) -> tuple[float, int]:
        """(coverage, shift index): the region's agreeing cells over the footprint area, at the
        shift that agrees best."""
        counts = ref.counts(region)
        k = int(np.argmax(counts))
        return min(1.0, float(counts[k]) / ref.area), k

    def _rank(self, score: float, coverage: float) -> float:
        return float(score * coverage**self.coverage_power)

    def _unions(self, heightmap: np.ndarray, masks: np.ndarray, scores: np.ndarray, ref: _Reference) -> list[tuple[int, ...]]:
        """Connected sets of 2 to ``max_pieces`` masks among the best candidates near the prior:
        two are neighbours when they touch, or when both touch a mask that stands over the
        footprint higher than the reference's top (rule 1)."""
        if self.max_pieces < 2:
            return []
        near = [i for i in np.argsort(-scores, kind="stable") if (masks[i] & ref.placed).any()][: self.piece_candidates]
        near = sorted(int(i) for i in near)
        kernel = np.ones((2 * self.adjacency_px + 1,) * 2, np.uint8)
        grown = [cv2.dilate(m.astype(np.uint8), kernel).astype(bool) for m in masks]

        def touch(i: int, j: int) -> bool:
            return bool((grown[i] & masks[j]).any() or (grown[j] & masks[i]).any())

        over = [masks[k] & ref.placed for k in range(len(masks))] if self.bridge_pieces else []
        bridges = [k for k, cells in enumerate(over) if cells.any() and np.percentile(heightmap[cells], TOP_PERCENTILE) > ref.top + self.cell_tolerance]
        touching = {(i, j) for i, j in combinations(near, 2) if touch(i, j) or any(k not in (i, j) and touch(i, k) and touch(j, k) for k in bridges)}

        def connected(group: tuple[int, ...]) -> bool:
            reached, frontier = {group[0]}, [group[0]]
            while frontier:
                a = frontier.pop()
                for b in group:
                    if b not in reached and ((a, b) in touching or (b, a) in touching):
                        reached.add(b)
                        frontier.append(b)
            return len(reached) == len(group)

        return [g for n in range(2, self.max_pieces + 1) for g in combinations(near, n) if connected(g)]

    def _part(self, mask: np.ndarray, ref: _Reference) -> tuple[np.ndarray, float, int]:
        """(part, coverage, shift index) of an (H, W) bool set of cells: its largest connected
        set of agreeing cells."""
        _, k = self._coverage(ref, mask)
        cells = (mask & ref.full(ref.agree, k)).astype(np.uint8)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(cells, connectivity=8)
        if count <= 1:
            return np.zeros_like(mask), 0.0, k
        part = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        # Close pinholes of noisy cells, never beyond the mask.
        part = cv2.morphologyEx(part.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool) & mask
        return part, self._coverage(ref, part)[0], k

    def match_pieces(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]) -> TargetMatch:
        """The target among masks that may split, merge or drop it (module docstring, rules 1-5).

        Args:
            heightmap: (H, W) float heights in metres.
            masks: (N, H, W) bool, the segmenter's masks.
            reference: (h, w) float32 top-down heights of the target alone, metres.
            prior_px: (row, col) where the target roughly is, heightmap pixels.
        Returns:
            A :class:`TargetMatch`; :func:`apply_match` gives the masks with the target as one.
        """
        heightmap, masks, reference, footprint = self._check(heightmap, masks, reference)
        hidden = TargetMatch(None, (), 0.0, 0.0, "hidden")
        if len(masks) == 0:
            return hidden
        ref = self._reference(heightmap, reference, footprint, prior_px)
        scores = np.array([self._region_score(heightmap, m, ref.top, ref.area, ref.placed) for m in masks])
        coverages = np.array([self._coverage(ref, m)[0] for m in masks])
        ranks = np.array([self._rank(s, c) for s, c in zip(scores, coverages)])
        found, union_rank = hidden, 0.0
        eligible = [i for i in range(len(masks)) if scores[i] >= self.min_score]
        if eligible:
            best = max(eligible, key=lambda i: (ranks[i], scores[i], -i))
            found = TargetMatch(best, (best,), float(scores[best]), float(coverages[best]), "mask", masks[best].copy())
            union_rank = ranks[best] * (1.0 + self.piece_margin)
        for group in self._unions(heightmap, masks, scores, ref):
            region: np.ndarray = np.any(masks[list(group)], axis=0)
            score = self._region_score(heightmap, region, ref.top, ref.area, ref.placed)
            coverage = self._coverage(ref, region)[0]
            if score >= self.min_score and self._rank(score, coverage) > union_rank:
                union_rank = self._rank(score, coverage)
                index = max(group, key=lambda i: (scores[i], -i))
                found = TargetMatch(index, group, score, coverage, "pieces", region)
        if found.index is not None:
            return found
        if self.part_min_purity is None:
            return hidden
        # Rules 3 and 4: a part of a merged mask, or of the cells above the table that no mask holds.
        masked: np.ndarray = np.any(masks, axis=0)
        unmasked: np.ndarray = (heightmap > self.footprint_height) & ~masked
        parts: list[tuple[float, int, TargetMatch]] = []
        # Candidates: each mask (its index), the unmasked cells (None), all cells above the table (-1).
        candidates: list[tuple[int | None, np.ndarray]] = [*enumerate(masks), (None, unmasked), (-1, masked | unmasked)]
        for i, cells in candidates:
            part, coverage, k = self._part(cells, ref)
            if coverage < self.part_min_coverage or part.sum() < self.part_min_area_px:
                continue
            purity = part.sum() / max(1, int((cells & ref.full(ref.inside, k)).sum()))
            score = self._region_score(heightmap, part, ref.top, ref.area, ref.placed)
            if purity < self.part_min_purity or score < max(self.min_score, self.part_min_score):
                continue
            if i is None:
                found = TargetMatch(None, (), score, coverage, "unmasked", part)
            elif i == -1:
                # The masks the part takes cells from; a part inside one mask or none was
                # already a candidate above.
                shares = (masks & part).sum(axis=(1, 2))
                pieces = tuple(int(j) for j in np.flatnonzero(shares))
                if len(pieces) < 2:
                    continue
                found = TargetMatch(int(np.argmax(shares)), pieces, score, coverage, "part", part)
            else:
                found = TargetMatch(i, (i,), score, coverage, "part", part)
            parts.append((self._rank(score, coverage), -len(parts), found))
        if parts:
            return max(parts, key=lambda p: p[:2])[2]
        return self._posed(heightmap, masks, ref, prior_px) if self.pose_min_score is not None else hidden

    def _posed(self, heightmap: np.ndarray, masks: np.ndarray, ref: _Reference, prior_px: tuple[float, float]) -> TargetMatch:
        """Rule 5: the mask near the prior whose extent best matches the reference's in another
        rest pose, or hidden."""
        assert self.pose_min_score is not None  # the caller checked
        reach_px = float(ref.extent[-1]) / self.pixel_size / 2 + self.prior_slack_px
        centroids = mask_centroids(masks)
        best, best_score = None, self.pose_min_score
        for i, mask in enumerate(masks):
            if mask.sum() < self.part_min_area_px or np.hypot(*(centroids[i] - np.asarray(prior_px))) > reach_px:
                continue
            mismatch = float(np.abs(np.log(region_extent(mask, heightmap, self.pixel_size) / ref.extent)).sum())
            score = float(np.exp(-mismatch / self.pose_tolerance))
            if score >= best_score:
                best, best_score = i, score
        if best is None:
            return TargetMatch(None, (), 0.0, 0.0, "hidden")
        return TargetMatch(best, (best,), best_score, self._coverage(ref, masks[best])[0], "pose", masks[best].copy())


def region_extent(region: np.ndarray, heights: np.ndarray, pixel_size: float) -> np.ndarray:
    """(3,) float64 metres, ascending: the two sides of an (H, W) bool region's minimum-area
    rectangle (``cv2.minAreaRect`` over its cells, one cell added for the cells' own width) and
    its top height (the 90th percentile of ``heights``, (H, W) metres, over it; at least one
    cell). Of a whole object resting on a face of its box, the box's sides in any such pose."""
    cells = np.argwhere(region).astype(np.float32)
    if len(cells) == 0:
        raise PerceptionError("the extent of an empty region")
    _, sides, _ = cv2.minAreaRect(cells)
    top = max(float(np.percentile(heights[region], TOP_PERCENTILE)), pixel_size)
    return np.sort(np.array([(sides[0] + 1) * pixel_size, (sides[1] + 1) * pixel_size, top]))


def merge_pieces(masks: np.ndarray, pieces: tuple[int, ...] | list[int]) -> tuple[np.ndarray, int]:
    """Fuse a split target's pieces into one mask.

    Args:
        masks: (N, H, W) bool.
        pieces: distinct indices into ``masks`` (one or more).
    Returns:
        (new_masks, target_index): (N - len(pieces) + 1, H, W) bool, the fused mask at the first
        piece's place and the other masks in their order; the fused mask's index.
    """
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.dtype != np.bool_:
        raise PerceptionError(f"masks must be bool (N, H, W), got {masks.shape} {masks.dtype}")
    pieces = sorted(int(i) for i in pieces)
    if not pieces or len(set(pieces)) != len(pieces) or pieces[0] < 0 or pieces[-1] >= len(masks):
        raise PerceptionError(f"pieces must be distinct indices into {len(masks)} masks, got {pieces}")
    first = pieces[0]
    fused = masks[pieces].any(axis=0)
    keep = [i for i in range(len(masks)) if i not in pieces[1:]]
    out = masks[keep].copy()
    out[keep.index(first)] = fused
    return out, keep.index(first)


def carve_part(masks: np.ndarray, pieces: int | tuple[int, ...] | list[int], part: np.ndarray, min_area_px: int = 12) -> tuple[np.ndarray, int]:
    """Cut merged masks into the target's part and the rest.

    The part takes the place of the first of ``pieces`` (the other pieces are removed); each
    connected piece of what is left of them (8-connected) with at least ``min_area_px`` cells
    becomes a mask right after it, in row-major order of its first cell; smaller slivers of the
    rest are left to no mask (a sliver is not a graspable object). The part may also hold cells
    that no mask holds, never cells of a mask outside ``pieces``.

    Args:
        masks: (N, H, W) bool.
        pieces: the merged mask, or several masks the target's cells were shared out among.
        part: (H, W) bool, the target's cells.
        min_area_px: the least cells a piece of the rest keeps as a mask.
    Returns:
        (new_masks, target_index): (N - len(pieces) + 1 + pieces of the rest, H, W) bool; the
        first piece's index.
    """
    masks, part = np.asarray(masks), np.asarray(part)
    if masks.ndim != 3 or masks.dtype != np.bool_:
        raise PerceptionError(f"masks must be bool (N, H, W), got {masks.shape} {masks.dtype}")
    chosen = sorted({int(pieces)} if isinstance(pieces, (int, np.integer)) else {int(i) for i in pieces})
    if not chosen or chosen[0] < 0 or chosen[-1] >= len(masks):
        raise PerceptionError(f"index {pieces} is not one of {len(masks)} masks")
    others = np.any(np.delete(masks, chosen, axis=0), axis=0) if len(chosen) < len(masks) else np.zeros(part.shape, bool)
    if part.shape != masks.shape[1:] or part.dtype != np.bool_ or not part.any() or not (part & np.any(masks[chosen], axis=0)).any() or (part & others).any():
        raise PerceptionError(f"part must be a non-empty bool {masks.shape[1:]} subset of mask {pieces} and of no other mask")
    kept = []
    for index in chosen:
        rest = masks[index] & ~part
        count, labels, stats, _ = cv2.connectedComponentsWithStats(rest.astype(np.uint8), connectivity=8)
        kept += [labels == k for k in range(1, count) if stats[k, cv2.CC_STAT_AREA] >= min_area_px]
    first = chosen[0]
    before = masks[:first]
    after = np.delete(masks, chosen, axis=0)[first:]
    out = np.concatenate([before, part[None], np.array(kept, dtype=bool).reshape(-1, *part.shape), after])
    return out, first


def resolve_target(
    matcher: TargetMatcher, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray, prior_px: tuple[float, float]
) -> tuple[np.ndarray, int | None]:
    """A segmenter's masks with the target as one mask, and its index (None: hidden): the
    tolerant match (:meth:`TargetMatcher.match_pieces`) applied (:func:`apply_match`). What a
    robot's perception hands the selector and the executor."""
    return apply_match(np.asarray(masks, dtype=bool), matcher.match_pieces(heightmap, masks, reference, prior_px))


def apply_match(masks: np.ndarray, match: TargetMatch, carve: bool = True) -> tuple[np.ndarray, int | None]:
    """The masks with the target as one mask, and its index (None while hidden).

    Pieces are fused (:func:`merge_pieces`); a part is cut out of its merged mask or masks
    (:func:`carve_part`) when ``carve``, else the merged mask (several fused) is named the
    target as it is; an unmasked target's region is appended as a new last mask.

    Args:
        masks: (N, H, W) bool, the masks ``match`` was found among.
        match: :meth:`TargetMatcher.match_pieces`'s answer.
        carve: cut a part out of its merged masks.
    Returns:
        (new_masks, target_index): (N', H, W) bool and the target's index among them.
    """
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.dtype != np.bool_:
        raise PerceptionError(f"masks must be bool (N, H, W), got {masks.shape} {masks.dtype}")
    if match.region is not None and match.region.shape != masks.shape[1:]:
        raise PerceptionError(f"the match's region is {match.region.shape}, the masks {masks.shape[1:]}")
    if match.kind == "hidden" or match.region is None:
        return masks, None
    if match.kind == "unmasked":
        return np.concatenate([masks, match.region[None]]), len(masks)
    if match.index is None or match.index >= len(masks):
        raise PerceptionError(f"the match names mask {match.index}, but there are {len(masks)} masks")
    if match.kind == "pieces":
        return merge_pieces(masks, match.pieces)
    if match.kind == "part" and carve:
        return carve_part(masks, match.pieces, match.region)
    if match.kind == "part" and len(match.pieces) > 1:  # not carved: the merged masks are the target
        return merge_pieces(masks, match.pieces)
    return masks, match.index


@dataclass
class TargetTracker:
    """Matches the target step after step, moving the prior to each match's centroid.

    Args:
        prior_px: (row, col) where the target is at the start (the task's hint).
        matcher: the scoring (defaults as :class:`TargetMatcher`).
        tolerant: match with :meth:`TargetMatcher.match_pieces` (split and merged masks) rather
            than :meth:`TargetMatcher.match`; the prior then moves to the centroid of the
            match's region.
    """

    prior_px: tuple[float, float]
    matcher: TargetMatcher = field(default_factory=TargetMatcher)
    tolerant: bool = True

    def update_match(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray) -> TargetMatch:
        """This step's :class:`TargetMatch` (hidden: the prior stays). Without ``tolerant`` it
        is :meth:`TargetMatcher.match`'s answer as a one-mask match."""
        masks = np.asarray(masks)
        if self.tolerant:
            found = self.matcher.match_pieces(heightmap, masks, reference, self.prior_px)
        else:
            index = self.matcher.match(heightmap, masks, reference, self.prior_px)
            if index is None:
                found = TargetMatch(None, (), 0.0, 0.0, "hidden")
            else:
                score = float(self.matcher.scores(heightmap, masks[index : index + 1], reference, self.prior_px)[0])
                found = TargetMatch(index, (index,), score, 0.0, "mask", masks[index].copy())
        if found.region is not None:
            r, c = mask_centroids(found.region[None])[0]
            self.prior_px = (float(r), float(c))
        return found

    def update(self, heightmap: np.ndarray, masks: np.ndarray, reference: np.ndarray) -> int | None:
        """The target's index among ``masks`` this step (None: hidden; the prior stays). With
        ``tolerant`` it is :attr:`TargetMatch.index`: the mask that is or contains the target (a
        split target's best piece, a merged mask), None also when no mask holds the target's
        cells (``"unmasked"``; the prior still moves). :meth:`update_match` and
        :func:`apply_match` give the masks with the target as one mask."""
        return self.update_match(heightmap, masks, reference).index
