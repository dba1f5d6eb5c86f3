"""Target matching on split, merged and dropped masks (TargetMatcher.match_pieces, apply_match)."""

import numpy as np
import pytest

from tests.fakes import H, W, observation_from_boxes, rect_mask
from unveiler.perception.camera import PerceptionError
from unveiler.perception.target_matching import TargetMatch, TargetMatcher, TargetTracker, apply_match, carve_part, merge_pieces, region_extent

REFERENCE = np.full((8, 8), 0.05, np.float32)  # the fake observations' target: 8 x 8 px, 5 cm
PRIOR = (43.5, 43.5)  # the centre of the target box (40, 40, 48, 48)


def scene(boxes, heights):
    """(heightmap, masks) of axis-aligned boxes (r0, c0, r1, c1), later boxes on top."""
    heightmap = np.zeros((H, W), np.float32)
    masks = np.zeros((len(boxes), H, W), bool)
    for i, (box, height) in enumerate(zip(boxes, heights)):
        masks[i] = rect_mask(*box)
        heightmap[masks[i]] = height
    return heightmap, masks


def test_a_split_target_is_rebuilt_from_its_pieces_and_fused_into_one_mask():
    # 0, 1: the target cut in two halves; 2: an occluder touching it (taller); 3: far away.
    heightmap, masks = scene([(40, 40, 48, 44), (40, 44, 48, 48), (40, 48, 48, 56), (70, 70, 78, 78)], [0.05, 0.05, 0.09, 0.05])
    assert TargetMatcher().match(heightmap, masks, REFERENCE, PRIOR) == 0  # one half alone
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "pieces" and found.pieces == (0, 1) and found.index in (0, 1)
    assert found.coverage == pytest.approx(1.0) and found.score > 0.9
    assert np.array_equal(found.region, rect_mask(40, 40, 48, 48))
    fused, target = apply_match(masks, found)
    assert fused.shape == (3, H, W) and target == 0
    assert np.array_equal(fused[0], rect_mask(40, 40, 48, 48)) and np.array_equal(fused[1:], masks[2:])


def test_three_pieces_in_any_order_make_one_target():
    boxes = [(70, 70, 78, 78), (40, 40, 48, 43), (40, 43, 48, 45), (40, 45, 48, 48)]
    heightmap, masks = scene(boxes, [0.05] * 4)
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "pieces" and found.pieces == (1, 2, 3)
    order = [2, 0, 3, 1]  # the matcher must not depend on the segmenter's order
    permuted = TargetMatcher().match_pieces(heightmap, masks[order], REFERENCE, PRIOR)
    assert permuted.pieces == (0, 2, 3) and np.array_equal(permuted.region, found.region)
    assert TargetMatcher(max_pieces=2).match_pieces(heightmap, masks, REFERENCE, PRIOR).pieces in ((1, 2), (2, 3))


def test_a_target_cut_in_two_by_an_object_lying_across_it_is_rebuilt_from_both_halves():
    # 0, 1: the target's halves either side of a 2-column bar (2) lying across it, 9 cm tall,
    # which the halves touch but not each other; 3: far away.
    boxes = [(40, 40, 48, 43), (40, 45, 48, 48), (36, 43, 52, 45), (70, 70, 78, 78)]
    heightmap, masks = scene(boxes, [0.05, 0.05, 0.09, 0.05])
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "pieces" and found.pieces == (0, 1)
    assert np.array_equal(found.region, masks[0] | masks[1])
    assert TargetMatcher(max_pieces=2).match_pieces(heightmap, masks, REFERENCE, PRIOR).pieces == (0, 1)
    assert TargetMatcher(max_pieces=2, bridge_pieces=False).match_pieces(heightmap, masks, REFERENCE, PRIOR).pieces != (0, 1)
    # A bar lower than the target is no object lying on it: the halves alone are no union (the
    # three masks, which touch, still are one).
    heightmap, masks = scene(boxes, [0.05, 0.05, 0.03, 0.05])
    assert TargetMatcher(max_pieces=2).match_pieces(heightmap, masks, REFERENCE, PRIOR).pieces != (0, 1)


def test_a_touching_neighbour_of_the_same_height_is_not_fused_with_the_target():
    heightmap, masks = scene([(40, 48, 48, 56), (40, 40, 48, 48)], [0.05, 0.05])
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "mask" and found.pieces == (1,) and found.index == TargetMatcher().match(heightmap, masks, REFERENCE, PRIOR) == 1
    assert apply_match(masks, found)[1] == 1 and apply_match(masks, found)[0] is masks


def test_the_target_is_cut_out_of_a_mask_merged_with_the_occluder_lying_on_it():
    # The target's left half shows at 5 cm; a 9 cm occluder lies on its right half; the
    # segmenter joined them into mask 0.
    heightmap, _ = scene([(40, 40, 48, 48), (38, 44, 50, 58), (70, 70, 78, 78)], [0.05, 0.09, 0.05])
    merged = rect_mask(40, 40, 48, 44) | rect_mask(38, 44, 50, 58)
    masks = np.stack([merged, rect_mask(70, 70, 78, 78)])
    assert TargetMatcher().match(heightmap, masks, REFERENCE, PRIOR) is None
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "part" and found.index == 0 and found.pieces == (0,) and found.coverage == pytest.approx(0.5)
    assert np.array_equal(found.region, rect_mask(40, 40, 48, 44))
    carved, target = apply_match(masks, found)
    assert target == 0 and carved.shape == (3, H, W)
    assert np.array_equal(carved[0], rect_mask(40, 40, 48, 44)) and np.array_equal(carved[1], rect_mask(38, 44, 50, 58)) and np.array_equal(carved[2], masks[1])
    kept, target = apply_match(masks, found, carve=False)
    assert kept is masks and target == 0
    assert TargetMatcher(part_min_purity=None).match_pieces(heightmap, masks, REFERENCE, PRIOR).kind == "hidden"


def test_a_big_occluder_lying_on_a_hidden_target_is_not_the_target():
    # A 12 x 12 object 9 cm tall over the whole footprint.
    heightmap, masks = scene([(38, 38, 50, 50), (70, 70, 78, 78)], [0.09, 0.05])
    for merged in (masks, np.stack([masks[0] | masks[1]])):
        assert TargetMatcher().match(heightmap, merged, REFERENCE, PRIOR) is None
        found = TargetMatcher().match_pieces(heightmap, merged, REFERENCE, PRIOR)
        assert found == TargetMatch(None, (), 0.0, 0.0, "hidden") and not found.visible and found.region is None
        unchanged, target = apply_match(merged, found)
        assert unchanged is merged and target is None


def test_the_purity_rule_against_an_occluders_rim():
    """A known limit of the default purity: the same object with its rim sloping down through
    the target's 5 cm. The rim's cells agree with the reference (a quarter of the footprint at
    the best shift) and fill 23 % of the object's cells over the footprint: a purity of 0.3
    rejects it, the default 0.15 (chosen on oblique tuning scenes, where a partly hidden
    target's visible cells fill as little) takes the rim for the target's uncovered top."""
    heightmap, masks = scene([(38, 38, 50, 50), (70, 70, 78, 78)], [0.05, 0.05])
    heightmap[39:49, 39:49] = 0.09
    assert TargetMatcher(part_min_purity=0.3).match_pieces(heightmap, masks, REFERENCE, PRIOR).kind == "hidden"
    rim = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert rim.kind == "part" and rim.coverage == pytest.approx(15 / 64)


def shared_target_scene(target_height=0.05):
    """The target's left half shows at ``target_height``; two 9 cm occluders lie on its right
    half and the segmenter grew each into one quarter of the target's visible cells."""
    heightmap, _ = scene([(40, 40, 48, 48), (38, 44, 44, 58), (44, 44, 50, 58), (70, 70, 78, 78)], [target_height, 0.09, 0.09, 0.05])
    upper = rect_mask(40, 40, 44, 44) | rect_mask(38, 44, 44, 58)
    lower = rect_mask(44, 40, 48, 44) | rect_mask(44, 44, 50, 58)
    return heightmap, np.stack([rect_mask(70, 70, 78, 78), upper, lower])


def test_a_target_shared_out_among_two_occluders_masks_is_cut_out_of_both():
    heightmap, masks = shared_target_scene()
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    # Each mask alone holds a quarter of the footprint; the part over all cells holds half.
    assert found.kind == "part" and found.pieces == (1, 2) and found.index in (1, 2) and found.coverage == pytest.approx(0.5)
    assert np.array_equal(found.region, rect_mask(40, 40, 48, 44))
    carved, target = apply_match(masks, found)
    assert target == 1 and carved.shape == (4, H, W)
    assert np.array_equal(carved[0], masks[0]) and np.array_equal(carved[1], found.region)
    assert np.array_equal(carved[2], rect_mask(38, 44, 44, 58)) and np.array_equal(carved[3], rect_mask(44, 44, 50, 58))
    fused, target = apply_match(masks, found, carve=False)
    assert target == 1 and fused.shape == (2, H, W) and np.array_equal(fused[1], masks[1] | masks[2])
    # The matcher must not depend on the segmenter's order.
    permuted = TargetMatcher().match_pieces(heightmap, masks[[2, 0, 1]], REFERENCE, PRIOR)
    assert permuted.pieces == (0, 2) and np.array_equal(permuted.region, found.region)


def test_a_part_must_agree_better_than_a_mask():
    # The shown half is 4 mm taller than the reference: its cells still agree (5 mm), but its
    # height costs score (exp(-0.004 / 0.02) = 0.82).
    heightmap, masks = shared_target_scene(0.054)
    assert TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR).score == pytest.approx(np.exp(-0.2), abs=1e-3)
    assert TargetMatcher(part_min_score=0.8).match_pieces(heightmap, masks, REFERENCE, PRIOR).kind == "part"
    assert TargetMatcher(part_min_score=0.85).match_pieces(heightmap, masks, REFERENCE, PRIOR).kind == "hidden"


def test_a_target_the_segmenter_dropped_is_found_in_the_unmasked_cells():
    heightmap, masks = scene([(40, 40, 48, 48), (40, 48, 48, 56)], [0.05, 0.09])
    masks = masks[1:]  # the target's cells are in no mask
    found = TargetMatcher().match_pieces(heightmap, masks, REFERENCE, PRIOR)
    assert found.kind == "unmasked" and found.index is None and found.pieces == () and found.visible
    assert np.array_equal(found.region, rect_mask(40, 40, 48, 48))
    grown, target = apply_match(masks, found)
    assert target == 1 and np.array_equal(grown[0], masks[0]) and np.array_equal(grown[1], found.region)


def test_on_clean_masks_it_agrees_with_match():
    cases = [
        observation_from_boxes([(40, 40, 48, 44), (40, 44, 48, 52), (70, 70, 78, 78)], target=0, heights=[0.05, 0.09, 0.05], prior=(43.5, 43.5)),
        observation_from_boxes([(38, 38, 50, 50), (70, 70, 78, 78)], target=None, heights=[0.09, 0.05], prior=(43.5, 43.5)),
        observation_from_boxes([(70, 70, 78, 78), (42, 42, 50, 50)], target=1, prior=(45.5, 45.5)),
    ]
    for obs in cases:
        args = (obs.heightmap, obs.masks, REFERENCE, obs.target_prior_px)
        assert TargetMatcher().match_pieces(*args).index == TargetMatcher().match(*args) == obs.target_index
    assert TargetMatcher().match_pieces(np.zeros((H, W), np.float32), np.zeros((0, H, W), bool), REFERENCE, PRIOR).kind == "hidden"


def test_the_tolerant_tracker_follows_the_fused_target():
    heightmap, masks = scene([(40, 40, 48, 44), (40, 44, 48, 48), (70, 70, 78, 78)], [0.05, 0.05, 0.05])
    tolerant = TargetTracker(prior_px=PRIOR)
    found = tolerant.update_match(heightmap, masks, REFERENCE)
    assert tolerant.tolerant and found.pieces == (0, 1) and tolerant.prior_px == pytest.approx((43.5, 43.5))
    strict = TargetTracker(prior_px=PRIOR, tolerant=False)
    assert strict.update(heightmap, masks, REFERENCE) == 0 and strict.prior_px == pytest.approx((43.5, 41.5))
    hidden = TargetTracker(prior_px=(10.0, 10.0))
    assert hidden.update(heightmap, masks, REFERENCE) is None and hidden.prior_px == (10.0, 10.0)


def test_merge_and_carve_keep_the_other_masks_in_order():
    masks = np.stack([rect_mask(0, 0, 4, 4), rect_mask(10, 10, 14, 14), rect_mask(20, 20, 24, 24), rect_mask(30, 30, 34, 34)])
    fused, target = merge_pieces(masks, (3, 1))
    assert target == 1 and fused.shape == (3, H, W)
    assert np.array_equal(fused[1], masks[1] | masks[3]) and np.array_equal(fused[0], masks[0]) and np.array_equal(fused[2], masks[2])
    # A mask of two blocks joined by a bridge: cut the bridge out; a 2-cell sliver is dropped.
    joined = rect_mask(50, 50, 60, 55) | rect_mask(50, 55, 60, 60) | rect_mask(50, 60, 60, 70) | rect_mask(60, 56, 61, 58)
    part = rect_mask(50, 55, 60, 60)
    carved, target = carve_part(np.stack([masks[0], joined]), 1, part)
    assert target == 1 and carved.shape == (4, H, W)
    assert np.array_equal(carved[1], part) and np.array_equal(carved[2], rect_mask(50, 50, 60, 55)) and np.array_equal(carved[3], rect_mask(50, 60, 60, 70))
    # A part cut out of two masks (and a cell of none) takes the first one's place; the rest of
    # both follows it, the masks between them keep their order.
    left, right = rect_mask(50, 40, 60, 50), rect_mask(50, 50, 60, 62)
    part = rect_mask(50, 46, 60, 54) | rect_mask(49, 48, 50, 49)
    carved, target = carve_part(np.stack([masks[0], left, masks[1], right]), (3, 1), part)
    assert target == 1 and carved.shape == (5, H, W)
    assert np.array_equal(carved[0], masks[0]) and np.array_equal(carved[1], part)
    assert np.array_equal(carved[2], rect_mask(50, 40, 60, 46)) and np.array_equal(carved[3], rect_mask(50, 54, 60, 62)) and np.array_equal(carved[4], masks[1])


def test_bad_inputs_are_named():
    masks = np.stack([rect_mask(0, 0, 4, 4), rect_mask(10, 10, 14, 14)])
    with pytest.raises(PerceptionError, match="pieces must be distinct"):
        merge_pieces(masks, (1, 1))
    with pytest.raises(PerceptionError, match="pieces must be distinct"):
        merge_pieces(masks, (0, 2))
    with pytest.raises(PerceptionError, match="subset of mask 0"):
        carve_part(masks, 0, masks[1])
    with pytest.raises(PerceptionError, match="index 5"):
        carve_part(masks, 5, masks[0])
    with pytest.raises(PerceptionError, match="of no other mask"):
        carve_part(masks, (0,), masks[0] | masks[1])
    with pytest.raises(ValueError, match="part_min_score"):
        TargetMatcher(part_min_score=1.5)
    with pytest.raises(ValueError, match="only 'pieces' and 'part' may have several"):
        TargetMatch(0, (0, 1), 1.0, kind="mask", region=masks[0])
    with pytest.raises(PerceptionError, match="masks must be bool"):
        merge_pieces(masks.astype(np.uint8), (0,))
    with pytest.raises(PerceptionError, match="region is"):
        apply_match(masks, TargetMatch(0, (0,), 1.0, 1.0, "mask", np.zeros((5, 5), bool)))
    with pytest.raises(ValueError, match="kind must be one of"):
        TargetMatch(0, (0,), 1.0, kind="other", region=masks[0])
    with pytest.raises(ValueError, match="no index and no pieces"):
        TargetMatch(None, (0,), 1.0, kind="mask", region=masks[0])
    with pytest.raises(ValueError, match="two or more pieces"):
        TargetMatch(0, (0,), 1.0, kind="pieces", region=masks[0])
    with pytest.raises(ValueError, match="region goes with"):
        TargetMatch(0, (0,), 1.0, kind="mask")
    with pytest.raises(ValueError, match="cell_tolerance must be positive"):
        TargetMatcher(cell_tolerance=0.0)
    with pytest.raises(ValueError, match="part_min_coverage"):
        TargetMatcher(part_min_coverage=0.0)
    with pytest.raises(PerceptionError, match="target reference"):
        TargetMatcher().match_pieces(np.zeros((H, W), np.float32), masks, np.zeros((8, 8), np.float32), PRIOR)


@pytest.mark.sim
def test_split_and_merged_masks_of_a_rendered_scene_still_give_the_target():
    from unveiler.eval.cases import shipped_cases
    from unveiler.perception.segmentation import mask_iou
    from unveiler.sim.env import ClutterEnv
    from unveiler.sim.observe import MaskDegradation, degrade_masks

    env = ClutterEnv()
    try:
        obs = None
        for case in sorted((shipped_cases() / "2-6-partial").glob("*.json")):
            _, info = env.reset(options={"case": case})
            if info["observation"].target_index is not None:
                obs = info["observation"]
                break
    finally:
        env.close()
    assert obs is not None
    truth = obs.masks[obs.target_index][None]
    args = (obs.target_reference, obs.target_prior_px)
    for degradation in (MaskDegradation(split=1.0), MaskDegradation(merge=1.0)):
        masks, _ = degrade_masks(obs.masks, list(range(obs.n_objects)), degradation, np.random.default_rng(0))
        new_masks, target = apply_match(masks, TargetMatcher().match_pieces(obs.heightmap, masks, *args))
        assert target is not None and mask_iou(new_masks[target][None], truth)[0, 0] > 0.8


# -- rule 5: a target in another rest pose --------------------------------------------------------

STANDING = np.full((6, 6), 0.10, np.float32)  # a 3 x 3 cm post standing 10 cm tall


def test_a_knocked_over_target_is_found_by_its_extent():
    # Lying on its side: a 10 x 3 cm footprint, 3 cm tall, where the standing post was.
    obs = observation_from_boxes([(40, 30, 46, 50), (70, 70, 78, 78)], target=0, heights=[0.03, 0.05], prior=(42.5, 39.5))
    matcher = TargetMatcher()
    found = matcher.match_pieces(obs.heightmap, obs.masks, STANDING, obs.target_prior_px)
    assert found.kind == "pose" and found.index == 0 and found.score == pytest.approx(1.0)
    assert apply_match(obs.masks, found)[1] == 0
    assert TargetMatcher(pose_min_score=None).match_pieces(obs.heightmap, obs.masks, STANDING, obs.target_prior_px).kind == "hidden"
    np.testing.assert_allclose(region_extent(obs.masks[0], obs.heightmap, 0.005), [0.03, 0.03, 0.10])


def test_an_object_lying_on_a_hidden_target_or_far_from_the_prior_is_not_it():
    # The same 10 x 3 cm object, but raised 10 cm by the post under it: its top is 13 cm.
    over = observation_from_boxes([(40, 30, 46, 50)], target=None, heights=[0.13], prior=(42.5, 39.5))
    assert TargetMatcher().match_pieces(over.heightmap, over.masks, STANDING, over.target_prior_px).kind == "hidden"
    # Lying as the target would, but 25 px (12.5 cm) from the prior: farther than half its length.
    far = observation_from_boxes([(40, 55, 46, 75)], target=None, heights=[0.03], prior=(42.5, 39.5))
    assert TargetMatcher().match_pieces(far.heightmap, far.masks, STANDING, far.target_prior_px).kind == "hidden"
    with pytest.raises(ValueError, match="pose_tolerance"):
        TargetMatcher(pose_tolerance=0.0)
    with pytest.raises(ValueError, match="pose_min_score"):
        TargetMatcher(pose_min_score=1.5)
