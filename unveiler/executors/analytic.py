"""The ``analytic`` executor: push-grasps planned from the heightmap and the object's mask.

Two variants behind one name (``make_executor("analytic", variant=...)``):

``"sample"`` - the paper's grasp-pose heuristic (Algorithm 2), used for demonstrations:
  1. V: start pixels whose gripper centre is free (height below the grasp height) and far
     enough inside the workspace that both fingers stay on the table at the widest aperture.
  2. C: the object's contour pixels. Algorithm 2 samples p1 ~ U(V) until some contour point
     lies within L-inf distance ``push_distance`` of it; we sample p1 uniformly from the
     pixels of V that have such a point, which is the same distribution without the loop
     (and tells "no valid action" apart from "unlucky").
  3. p2 ~ U(contour points within the push distance of p1); theta = the direction p1 -> p2
     quantised to 22.5 degrees. The paper writes -arctan2(p2 - p1) because image rows grow
     downward: in world terms theta = atan2(-(r2 - r1), c2 - c1).
  4. aperture ~ U(aperture limits); the push starts at p1's cell centre.
  The paper's ``1.05 * p1`` is not used: scaling a position by 1.05 moves it away from the
  workspace origin by up to 12.5 mm at the table's edge and by nothing at its centre, which
  has no geometric meaning in a frame where pixel centres map exactly to world points (it
  compensated a calibration offset in the authors' setup). Draws depend only on (seed,
  observation, object), see :func:`~unveiler.core.seeding.observation_rng`.

``"clearance"`` (default) - a deterministic planner that scores every (rotation bin, start
  pixel) and returns its best, with the scores as its (16, H, W) map. In the frame of bin k
  (push along +col, see :mod:`unveiler.perception.rotation`) a push-grasp starting at (r, c)
  has its two fingers on rows at distance [a/2, a/2 + thickness] from row r, and sweeps them
  from column c to c + push. It is feasible when
    - the object's height exceeds the grasp height somewhere (else fingers pass over it);
    - the aperture a = object width across the push + 2 * ``side_margin``, within the limits
      (the object must fit between the fingers), and the whole object lies between the finger
      rows;
    - both finger footprints, grown by ``descent_margin`` outward and along the push, are free where they
      descend (below the grasp height less ``descent_margin``: a heightmap cell holds the
      highest point sampled in it, and sloped object sides reach past it), and so is the
      palm's footprint (below grasp height + finger length), else the primitive aborts with a
      collision;
    - both finger footprints stay inside the workspace at the start and the end of the push;
    - at the end of the push the object lies between the finger pads and at most
      ``intruder_tolerance_px`` cells of anything else do (else a multi-object grasp).
  Its score is ``capture * (1 - plough) * (1 - intrusion)``: capture is the fraction of the pad
  area the object fills at closing (relative to the most it could fill), plough the fraction
  of the fingers' swept path occupied by anything (the clutter the fingers would shove),
  intrusion the fraction of the pad area other objects fill. The map holds
  ``score / temperature`` as logits, -inf where infeasible.

Unknown cells (``Observation.unknown``, cells no camera saw): the clearance variant treats them
as blocked for the fingers' descent, like a cell above the grasp height
(:class:`~unveiler.executors.footprints.CollisionCheck`); everything else reads the heights the
observation holds there. The sample variant models no finger (Algorithm 2 checks the gripper
centre alone): it takes no start on an unknown cell. Without unknown cells both are unchanged.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from unveiler.core.geometry import N_ROTATIONS, GripperSpec, angle_bin, bin_angle
from unveiler.core.registry import register_executor
from unveiler.core.seeding import observation_rng
from unveiler.core.types import ExecutionPlan, Observation, PushGrasp
from unveiler.core.validation import OptionError, boolean, integer, non_negative_number, one_of, positive_number
from unveiler.executors.footprints import BoxSums, CollisionCheck, FingerGeometry, capture_hits, too_low_reason, unknown_in_bins
from unveiler.executors.memory import TriedStarts
from unveiler.perception.masks import mask_contours
from unveiler.perception.rotation import rotate_from_bin, rotated_scene, to_bin_frame

VARIANTS = ("clearance", "sample")


def _first_blocking(captures: np.ndarray, descent_free: np.ndarray, alone: np.ndarray, inside: np.ndarray) -> str:
    """Why a bin has no feasible start: the first condition that no capturing start meets."""
    if not captures.any():
        return "cannot_capture"
    if not (captures & descent_free).any():
        return "descent_blocked"
    if not (captures & descent_free & alone).any():
        return "other_object_between_fingers"
    return "fingers_off_table"


@register_executor("analytic")
class AnalyticExecutor:
    """Push-grasps from geometry alone (variants and rules in the module docstring).

    Args:
        variant: ``"clearance"`` (deterministic, with score maps) or ``"sample"`` (Algorithm 2).
        gripper: the gripper's dimensions, grasp height and push distance.
        side_margin: free space in metres wanted on each side of the object inside the fingers.
        temperature: divides the clearance scores (in [0, 1]) to give the maps' logits.
        descent_margin: clearance in metres wanted around and below the fingers where they
            descend (measured in simulation: without it, 10 of 30 9-12-object episodes of the
            oracle selector repeated a descent onto an object's sloped edge).
        intruder_tolerance_px: heightmap cells of other objects allowed between the finger
            pads at closing (rasterisation puts a touching neighbour's edge there; more than
            a couple of cells is a second object in the grasp). They lower the score.
        seed: the ``"sample"`` variant's seed.
        avoid_repeats: the clearance variant vetoes starts it already chose on an unchanged
            scene this episode (:mod:`unveiler.executors.memory`); ``reset()`` starts an
            episode.
    """

    def __init__(
        self,
        variant: str = "clearance",
        gripper: GripperSpec | None = None,
        side_margin: float = 0.005,
        temperature: float = 0.05,
        descent_margin: float = 0.005,
        intruder_tolerance_px: int = 2,
        seed: int = 0,
        avoid_repeats: bool = True,
    ) -> None:
        self.variant = one_of("analytic executor variant", variant, VARIANTS)
        if gripper is not None and not isinstance(gripper, GripperSpec):
            raise OptionError(f"gripper must be a GripperSpec or None, got {gripper!r} ({type(gripper).__name__})")
        self.gripper = gripper or GripperSpec()
        self.side_margin = non_negative_number("side_margin (metres)", side_margin)
        self.temperature = positive_number("temperature", temperature)
        self.descent_margin = non_negative_number("descent_margin (metres)", descent_margin)
        self.intruder_tolerance_px = integer("intruder_tolerance_px", intruder_tolerance_px, minimum=0)
        self.seed = integer("seed", seed)
        self.tried = TriedStarts() if boolean("avoid_repeats", avoid_repeats) and variant == "clearance" else None

    def reset(self) -> None:
        """A new episode: forget the starts tried."""
        if self.tried is not None:
            self.tried.reset()

    def plan(self, obs: Observation, index: int) -> ExecutionPlan:
        index = obs.check_index(index)
        if self.variant == "sample":
            return self._plan_sampled(obs, index)
        return self._plan_clearance(obs, index)

    # -- Algorithm 2 ---------------------------------------------------------------------------

    def _plan_sampled(self, obs: Observation, index: int) -> ExecutionPlan:
        g, s = self.gripper, obs.pixel_size
        h, w = obs.shape
        reach = math.ceil((g.aperture_max / 2 + g.finger_thickness) / s)
        valid = np.zeros(obs.shape, dtype=bool)
        valid[reach : h - reach, reach : w - reach] = True
        valid &= obs.heightmap < g.grasp_height
        if obs.unknown is not None:
            valid &= ~obs.unknown
        contour = mask_contours(obs.masks[index])
        push_px = max(1, round(g.push_distance / s))
        # L-inf distance < push_px from some contour point: a square dilation of the contour.
        contour_map = np.zeros(obs.shape, dtype=np.uint8)
        contour_map[contour[:, 0], contour[:, 1]] = 1
        near = cv2.dilate(contour_map, np.ones((2 * push_px - 1, 2 * push_px - 1), np.uint8)).astype(bool)
        starts = np.argwhere(valid & near)
        if starts.size == 0:
            return ExecutionPlan.no_valid_action("no free start pixel within the push distance of the object", variant="sample")
        rng = observation_rng(self.seed, obs, index)
        p1 = starts[rng.integers(len(starts))]
        close = contour[np.max(np.abs(contour - p1), axis=1) < push_px]
        p2 = close[rng.integers(len(close))]
        rotation_bin = angle_bin(math.atan2(-(p2[0] - p1[0]), p2[1] - p1[1]))
        aperture = float(rng.uniform(g.aperture_min, g.aperture_max))
        x, y = obs.workspace.pixel_to_world(p1)
        grasp = PushGrasp((x, y), bin_angle(rotation_bin), aperture, pixel=(int(p1[0]), int(p1[1])), rotation_bin=rotation_bin)
        return ExecutionPlan(grasp, info={"variant": "sample", "push_target_px": [int(p2[0]), int(p2[1])], "n_starts": len(starts)})

    # -- deterministic clearance planner -------------------------------------------------------

    def _plan_clearance(self, obs: Observation, index: int) -> ExecutionPlan:
        g, s = self.gripper, obs.pixel_size
        mask = obs.masks[index]
        too_low = too_low_reason(obs.heightmap, mask, index, g)
        if too_low is not None:
            return ExecutionPlan.no_valid_action(too_low, variant="clearance")
        scene = rotated_scene(obs)
        unknown = unknown_in_bins(obs)
        padding = scene.padding
        geometry = FingerGeometry.of(g, s, self.descent_margin)
        finger_px, margin = geometry.finger_px, geometry.margin
        end_cols, swept_cols = geometry.end_cols, geometry.swept_cols

        logits = np.full((N_ROTATIONS, padding.size, padding.size), -np.inf, dtype=np.float32)
        apertures = np.full(N_ROTATIONS, np.nan)
        reasons: dict[str, int] = {}
        for k in range(N_ROTATIONS):
            rot_heights = scene.nearest[k]
            rot_object = to_bin_frame(mask, k)
            occupied = rot_heights > g.grasp_height
            graspable = occupied & rot_object
            rows = np.flatnonzero(graspable.any(axis=1))
            if rows.size == 0:  # the object vanished under nearest-neighbour rotation (one-pixel sliver)
                reasons["object_lost_in_rotation"] = reasons.get("object_lost_in_rotation", 0) + 1
                continue
            width = (rows[-1] - rows[0] + 1) * s
            aperture = width + 2 * self.side_margin
            if aperture > g.aperture_max:
                reasons["too_wide"] = reasons.get("too_wide", 0) + 1
                continue
            aperture = max(aperture, g.aperture_min)
            inner, outer = geometry.finger_rows(aperture)  # rows |d| <= inner lie strictly between the fingers
            # Only starts on rows r for which every object row lies within r - inner .. r + inner
            # can be feasible: every test below covers that band of rows alone (the sums of the
            # whole map's test on those rows, a few rows' work instead of P).
            first, stop = max(0, rows[-1] - inner), min(padding.size, rows[0] + inner + 1)
            if stop <= first:
                reasons["cannot_capture"] = reasons.get("cannot_capture", 0) + 1
                continue
            band = (first, stop)
            collisions = CollisionCheck(
                rot_heights, k, obs.shape, geometry, g, self.descent_margin, anchor_rows=band, unknown=None if unknown is None else unknown[k]
            )
            others = occupied & ~rot_object

            finger_rows = ((-outer, -(inner + 1)), (inner + 1, outer))
            descent_hits = collisions.descent_hits(inner, outer)
            on_table = collisions.fingers_inside(inner, outer)
            occupied_sums = BoxSums(occupied, margin, band)
            plough = sum(occupied_sums.box(fr, swept_cols) for fr in finger_rows)
            capture = capture_hits(graspable, geometry, inner, anchor_rows=band)  # the reach check, shared with the fcn decoder
            intruders = BoxSums(others, margin, band).box((-inner, inner), end_cols)

            feasible = (descent_hits == 0) & on_table & (capture > 0) & (intruders <= self.intruder_tolerance_px)
            if not feasible.any():
                reason = _first_blocking(capture > 0, descent_hits == 0, intruders <= self.intruder_tolerance_px, on_table)
                reasons[reason] = reasons.get(reason, 0) + 1
                continue
            best_capture = min(int(graspable.sum()), (2 * inner + 1) * finger_px)
            swept_area = 2 * (outer - inner) * (swept_cols[1] - swept_cols[0] + 1)
            score = (capture / best_capture) * (1.0 - plough / swept_area) * (1.0 - intruders / (2 * inner + 1) / finger_px)
            logits[k, first:stop] = np.where(feasible, np.maximum(score, 1e-6) / self.temperature, -np.inf)
            apertures[k] = aperture

        # Turned back to the heightmap frame (nearest neighbour, as unrotate_score_maps): a bin
        # without a feasible start stays -inf everywhere, so only the others are turned.
        score_maps = np.full((N_ROTATIONS, *obs.shape), -np.inf, dtype=np.float32)
        for feasible_bin in np.flatnonzero(~np.isnan(apertures)).tolist():
            score_maps[feasible_bin] = padding.crop(rotate_from_bin(logits[feasible_bin], feasible_bin, "nearest", -np.inf))
        # The aperture belongs to the bin: with it, every finite map entry is a complete action.
        info: dict[str, Any] = {"variant": "clearance", "infeasible_bins": reasons, "bin_apertures": [None if np.isnan(a) else float(a) for a in apertures]}
        if obs.unknown is not None:
            info["unknown_cells"] = int(obs.unknown.sum())
        if self.tried is not None:
            score_maps, info["tried_starts"] = self.tried.veto(obs, score_maps)
        if not np.isfinite(score_maps).any():
            return ExecutionPlan.no_valid_action("no feasible push-grasp in any rotation (that was not tried on this scene)", score_maps=score_maps, **info)
        k, r, c = (int(i) for i in np.unravel_index(int(np.argmax(score_maps)), score_maps.shape))
        x, y = obs.workspace.pixel_to_world((r, c))
        grasp = PushGrasp((x, y), bin_angle(int(k)), float(apertures[k]), pixel=(int(r), int(c)), rotation_bin=int(k))
        info["score"] = float(score_maps[k, r, c]) * self.temperature
        info["n_feasible"] = int(np.isfinite(score_maps).sum())
        if self.tried is not None:
            self.tried.remember(obs, grasp)
        return ExecutionPlan(grasp, score_maps=score_maps, info=info)
