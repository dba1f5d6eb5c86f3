"""Perception in the loop (issue 20, item 4): which bodies a segmented mask covers, the
observation a segmenter and the target matcher make of a fused heightmap, and ClutterEnv's
``masks`` option."""

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from tests.fakes import WORKSPACE
from unveiler.core.types import Outcome
from unveiler.eval.cases import shipped_cases
from unveiler.nn.checkpoints import CheckpointError
from unveiler.perception.heightmap import FusedHeightmap
from unveiler.perception.learned_segmenter import SHIPPED_WEIGHTS
from unveiler.perception.segmentation import DepthSegmenter
from unveiler.perception.target_matching import TargetMatcher
from unveiler.sim.env import ClutterEnv
from unveiler.sim.observe import MaskDegradation, mask_groups, segmented_observation

SHIPPED_SEGMENTER = Path(str(resources.files("unveiler.assets") / "weights" / SHIPPED_WEIGHTS))

# -- mask_groups ----------------------------------------------------------------------------------

BODY_A, BODY_B = 7, 12  # ids that are not 0, 1, ...: the groups must name bodies, not ranks
BODIES = np.full((20, 20), -1)
BODIES[2:10, 2:10] = BODY_A  # 64 cells
BODIES[2:10, 10:18] = BODY_B  # 64 cells, touching A


def region(r0, c0, r1, c1):
    mask = np.zeros((20, 20), bool)
    mask[r0:r1, c0:c1] = True
    return mask


def test_a_merged_mask_covers_both_bodies_and_a_split_piece_its_own():
    masks = np.stack(
        [
            region(2, 2, 10, 18),  # A and B merged
            region(2, 2, 6, 10),  # the top half of A
            region(2, 2, 4, 10),  # a quarter of A: it is all A
            region(2, 2, 10, 11),  # A with a sliver of B: B's sliver is neither half of B nor of the mask
        ]
    )
    assert mask_groups(masks, BODIES) == [(BODY_A, BODY_B), (BODY_A,), (BODY_A,), (BODY_A,)]


def test_a_false_detection_covers_no_body():
    masks = np.stack(
        [
            region(12, 2, 18, 10),  # the table only
            region(8, 10, 16, 18),  # mostly table, a quarter of B: under half of either
            np.zeros((20, 20), bool),  # empty
        ]
    )
    assert mask_groups(masks, BODIES) == [(), (), ()]
    assert mask_groups(masks[:0], BODIES) == []


# -- segmented_observation ---------------------------------------------------------------------------

TARGET, OTHER = 3, 4
H, W = WORKSPACE.shape
REFERENCE = np.full((8, 8), 0.05, np.float32)  # the target seen alone: 8 x 8 cells, 5 cm
PRIOR = (43.5, 43.5)


def scene():
    """A fused heightmap: the 5 cm target (body 3) beside a 9 cm box (body 4); a hole no camera
    saw in the box and a patch of unseen table."""
    heights = np.zeros((H, W), np.float32)
    labels = np.full((H, W), -1, np.int32)
    heights[40:48, 40:48], labels[40:48, 40:48] = 0.05, TARGET
    heights[40:48, 48:56], labels[40:48, 48:56] = 0.09, OTHER
    observed = np.ones((H, W), bool)
    observed[43:47, 49:53] = False  # 4 x 4: wider than a sampling gap (2 cells), so unknown
    observed[70:80, 70:80] = False
    heights[~observed], labels[~observed] = 0.0, -1
    color = np.zeros((H, W, 3), np.uint8)
    color[labels == TARGET] = (200, 30, 30)
    return FusedHeightmap(heights, color, labels, observed)


def box(r0, c0, r1, c1):
    mask = np.zeros((H, W), bool)
    mask[r0:r1, c0:c1] = True
    return mask


class FixedSegmenter:
    """Returns the masks it was built with, and records what it was given (takes ``unknown``)."""

    def __init__(self, masks):
        self.masks, self.calls = np.asarray(masks, bool).reshape(-1, H, W), []

    def segment(self, heightmap, color=None, unknown=None):
        self.calls.append((heightmap, color, unknown))
        return self.masks


class PlainSegmenter:
    """A segmenter of the plain protocol (no ``unknown``), returning fixed masks."""

    def __init__(self, masks):
        self.masks = np.asarray(masks, bool)

    def segment(self, heightmap, color=None):
        return self.masks


def observe(segmenter, fused=None):
    return segmented_observation(fused or scene(), REFERENCE, PRIOR, WORKSPACE, segmenter, TargetMatcher())


def test_the_segmenters_masks_lose_unseen_cells_and_the_matcher_finds_the_target():
    fused = scene()
    masks = [box(40, 40, 48, 48), box(40, 48, 48, 56), box(72, 72, 78, 78), np.zeros((H, W), bool)]  # the third lies in unseen table
    segmenter = FixedSegmenter(masks)
    obs, groups = observe(segmenter, fused)
    heightmap, color, unknown = segmenter.calls[0]
    np.testing.assert_array_equal(unknown, ~fused.observed)  # told which cells no camera saw (no gap here is narrow enough to fill)
    np.testing.assert_array_equal(heightmap, fused.heightmap)  # unseen cells read as table: the heightmap as fused
    assert color is fused.color
    assert obs.n_objects == 2  # the mask over unseen cells and the empty one are gone
    np.testing.assert_array_equal(obs.masks[0], masks[0])
    np.testing.assert_array_equal(obs.masks[1], masks[1] & fused.observed)
    assert obs.target_index == 0 and groups == [(TARGET,), (OTHER,)]
    np.testing.assert_array_equal(obs.heightmap, fused.heightmap)
    assert obs.target_prior_px == PRIOR and obs.pixel_size == WORKSPACE.pixel_size


def test_the_target_index_follows_the_mask_order():
    obs, groups = observe(FixedSegmenter([box(40, 48, 48, 56), box(40, 40, 48, 48)]))
    assert obs.target_index == 1 and groups == [(OTHER,), (TARGET,)]


def test_a_merged_target_is_carved_out_and_a_dropped_one_is_added():
    merged, groups = observe(FixedSegmenter([box(40, 40, 48, 56)]))
    # The tolerant matcher cuts the target's cells out of the mask it shares with a neighbour.
    assert merged.n_objects == 2 and groups[merged.target_index] == (TARGET,) and sorted(groups) == [(TARGET,), (OTHER,)]
    # A target the segmenter left out is found in the raised cells no mask holds, and added.
    only_other, groups = observe(FixedSegmenter([box(40, 48, 48, 56)]))
    assert only_other.target_index == 1 and groups == [(OTHER,), (TARGET,)]


def test_a_plain_segmenters_masks_lose_the_unseen_cells_too():
    masks = np.stack([box(40, 40, 48, 48), box(40, 48, 48, 56)])
    obs, groups = observe(PlainSegmenter(masks))
    assert not (obs.masks & ~scene().observed).any() and groups == [(TARGET,), (OTHER,)]


def test_masks_only_over_unseen_cells_are_no_observation():
    assert observe(FixedSegmenter([box(70, 70, 80, 80), box(72, 72, 74, 74)])) == (None, [])


def test_no_masks_at_all_are_no_observation():
    assert observe(FixedSegmenter(np.zeros((0, H, W), bool))) == (None, [])


# -- ClutterEnv(masks=...) --------------------------------------------------------------------------------


@pytest.mark.parametrize("masks, error, message", [("sam", ValueError, "masks must be one of"), (3, TypeError, "got int"), (object(), TypeError, "got object")])
def test_a_bad_mask_source_is_refused(masks, error, message):
    with pytest.raises(error, match=message):
        ClutterEnv(masks=masks)


@pytest.mark.parametrize("masks", ["depth", DepthSegmenter()], ids=["name", "segmenter"])
def test_degraded_masks_and_a_segmenter_are_refused_together(masks):
    with pytest.raises(ValueError, match="leave degradation out"):
        ClutterEnv(masks=masks, degradation=MaskDegradation(merge=0.3))


@pytest.mark.skipif(SHIPPED_SEGMENTER.is_file(), reason="segmenter weights are shipped")
@pytest.mark.parametrize("masks", ["learned"])
def test_the_learned_mask_source_without_weights_says_how_to_train_them(masks):
    with pytest.raises(CheckpointError, match="unveiler train-segmenter"):
        ClutterEnv(masks=masks)


CASE = shipped_cases() / "9-12-partial" / "case-2000040000.json"


def check_groups(env, obs):
    """One group per mask, of the scene's bodies; the target index names a mask over the target."""
    groups = env.mask_bodies()
    assert obs is not None and len(groups) == obs.n_objects
    assert all(set(g) <= set(env.bodies) for g in groups)
    if obs.target_index is not None:
        assert 0 <= obs.target_index < obs.n_objects and env.target_body in groups[obs.target_index]
    return groups


@pytest.mark.sim
def test_the_depth_segmenters_masks_in_the_simulator():
    env = ClutterEnv(masks="depth", degradation=MaskDegradation())  # an inactive degradation is no error
    try:
        assert env.mask_source == "depth" and isinstance(env.segmenter, DepthSegmenter)
        _, info = env.reset(options={"case": CASE})
        obs = info["observation"]
        groups = check_groups(env, obs)
        assert obs.target_index is not None  # partly occluded: the target is in view
        assert any(groups)  # some mask covers a body
        assert info["acceptable"] and all(0 <= i < obs.n_objects for i in info["acceptable"])
        # A removal of an acceptable mask, and the groups of the state after it.
        _, _, _, _, info = env.step_ideal(info["acceptable"][0])
        assert isinstance(info["outcome"], Outcome)
        if info["observation"] is not None:
            check_groups(env, info["observation"])
    finally:
        env.close()


class CountingDepthSegmenter:
    """A segmenter object (not a name): the depth segmenter's masks, counting its calls."""

    def __init__(self):
        self.calls = 0

    def segment(self, heightmap, color=None):
        self.calls += 1
        return DepthSegmenter().segment(heightmap, color)


@pytest.mark.sim
def test_a_segmenter_object_is_a_mask_source_named_by_its_class():
    segmenter = CountingDepthSegmenter()
    env = ClutterEnv(masks=segmenter)
    try:
        assert env.mask_source == "CountingDepthSegmenter" and env.segmenter is segmenter
        _, info = env.reset(options={"case": CASE})
        assert segmenter.calls == 1
        check_groups(env, info["observation"])
    finally:
        env.close()


@pytest.mark.sim
def test_an_ideal_step_on_a_false_detection_removes_nothing():
    """A mask over no body (a segmenter's false detection) is no valid action, not a multi-object grasp."""
    env = ClutterEnv(masks="depth")
    try:
        env.reset(options={"case": CASE})
        env._groups[0] = ()  # the first mask now covers no simulator body
        before = set(env.world.objects)
        _, _, terminated, _, info = env.step_ideal(0)
        assert info["outcome"] is Outcome.NO_VALID_ACTION and set(env.world.objects) == before and not terminated
    finally:
        env.close()
