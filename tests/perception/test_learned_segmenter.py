"""The learned segmenter: its U-Net, its input planes, the post-processing from probability maps
to instances, the segmenter's checks and its registry (issue 20, item 1)."""

from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import torch

from unveiler.nn.checkpoints import CheckpointError
from unveiler.nn.unet import UNet
from unveiler.perception.camera import PerceptionError
from unveiler.perception.learned_segmenter import (
    IN_CHANNELS,
    OUTPUTS,
    SHIPPED_WEIGHTS,
    LearnedSegmenter,
    SegmenterNetConfig,
    instances_from_maps,
    network_inputs,
)
from unveiler.perception.segmentation import (
    DEFAULT_SEGMENTER,
    MASK_SOURCES,
    SEGMENTERS,
    DepthSegmenter,
    Segmenter,
    check_mask_source,
    make_segmenter,
)

SMALL = SegmenterNetConfig(widths=(4, 8))
SHIPPED = Path(str(resources.files("unveiler.assets") / "weights" / SHIPPED_WEIGHTS))

# Two 20 x 15 squares side by side in a 40 x 40 map: A in columns 5-19, B in columns 20-34.
SIDE = 40
SQUARE_A = np.zeros((SIDE, SIDE), bool)
SQUARE_A[10:30, 5:20] = True
SQUARE_B = np.zeros((SIDE, SIDE), bool)
SQUARE_B[10:30, 20:35] = True
LOW, HIGH = 0.05, 0.95


def maps(foreground_cells, boundary_cells=None):
    """(foreground, boundary) float32 probability maps: HIGH on the given cells, LOW elsewhere."""
    fg = np.where(foreground_cells, HIGH, LOW).astype(np.float32)
    bd = np.full(fg.shape, LOW, np.float32) if boundary_cells is None else np.where(boundary_cells, HIGH, LOW).astype(np.float32)
    return fg, bd


def instances(fg, bd, min_seed_px=3, min_area_px=8):
    return instances_from_maps(fg, bd, 0.5, 0.5, min_seed_px, min_area_px)


def assert_disjoint_masks(masks, shape):
    assert masks.dtype == np.bool_ and masks.ndim == 3 and masks.shape[1:] == shape
    assert masks.sum(axis=0).max(initial=0) <= 1  # no cell in two masks


# -- the U-Net ---------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(100, 100), (37, 53), (1, 1), (16, 5)])
def test_the_unet_keeps_the_input_size_for_any_size(shape):
    net = UNet(3, 2, (4, 8, 8)).eval()
    with torch.inference_mode():
        out = net(torch.zeros(2, 3, *shape))
    assert out.shape == (2, 2, *shape)


def test_the_unet_trains_on_odd_sizes_and_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    net = UNet(IN_CHANNELS, len(OUTPUTS), (4, 8))
    out = net(torch.randn(2, IN_CHANNELS, 37, 53))
    assert out.shape == (2, 2, 37, 53)
    out.square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


@pytest.mark.parametrize("widths", [(8,), (), (8, 0), (4, -1, 8)])
def test_the_unet_refuses_fewer_than_two_positive_widths(widths):
    with pytest.raises(ValueError, match="UNet widths must be at least two positive channel counts"):
        UNet(1, 1, widths)


# -- the input planes ----------------------------------------------------------------------------


def test_network_inputs_scale_heights_and_blank_unobserved_cells():
    heights = np.array([[0.0, 0.05, 0.5], [0.02, 0.1, 0.03]], np.float32)
    observed = np.array([[True, True, True], [True, True, False]])
    x = network_inputs(heights, None, observed, height_scale=0.1)
    assert x.shape == (IN_CHANNELS, 2, 3) and x.dtype == np.float32
    np.testing.assert_allclose(x[0], [[0.0, 0.5, 3.0], [0.2, 1.0, 0.0]], atol=1e-6)  # 0.5 m clips at 3; unobserved is 0
    np.testing.assert_array_equal(x[1], observed.astype(np.float32))
    assert not x[2:].any()  # no colour: the flag and the RGB planes are 0


def test_network_inputs_centre_the_colour_and_flag_it():
    heights = np.full((2, 2), 0.05, np.float32)
    observed = np.array([[True, False], [True, True]])
    color = np.array([[[255, 0, 51], [255, 255, 255]], [[0, 0, 0], [102, 153, 204]]], np.uint8)
    x = network_inputs(heights, color, observed, height_scale=0.1)
    np.testing.assert_array_equal(x[2], np.ones((2, 2), np.float32))  # colour given everywhere
    np.testing.assert_allclose(x[3:, 0, 0], [0.5, -0.5, 0.2 - 0.5], atol=1e-6)
    np.testing.assert_allclose(x[3:, 1, 1], [0.4 - 0.5, 0.6 - 0.5, 0.8 - 0.5], atol=1e-6)
    assert not x[3:, 0, 1].any()  # an unobserved cell's colour is not shown


# -- from probability maps to instances -------------------------------------------------------------


def test_a_boundary_band_splits_two_touching_squares():
    band = np.zeros((SIDE, SIDE), bool)
    band[10:30, 19:21] = True  # the contact: one cell on each side
    masks = instances(*maps(SQUARE_A | SQUARE_B, band))
    assert_disjoint_masks(masks, (SIDE, SIDE))
    assert len(masks) == 2
    np.testing.assert_array_equal(masks.any(axis=0), SQUARE_A | SQUARE_B)  # the band's cells too
    found = sorted(masks, key=lambda m: np.flatnonzero(m.any(0))[0])
    for mask, square in zip(found, (SQUARE_A, SQUARE_B)):
        assert (mask & square).sum() / (mask | square).sum() >= 0.9  # split at the contact, give or take a column


def test_without_a_boundary_band_two_touching_squares_are_one_object():
    masks = instances(*maps(SQUARE_A | SQUARE_B))
    assert len(masks) == 1
    np.testing.assert_array_equal(masks[0], SQUARE_A | SQUARE_B)


def test_a_seed_smaller_than_min_seed_px_is_not_an_object():
    # B is all boundary but for a 2-cell seed; A is one clean object.
    fg, bd = maps(SQUARE_A | SQUARE_B, SQUARE_B)
    bd[20, 27:29] = LOW
    masks = instances(fg, bd, min_seed_px=3)
    assert len(masks) == 1 and masks[0][SQUARE_A].all()  # B's cells may join A, but B is no object of its own
    assert len(instances(fg, bd, min_seed_px=2)) == 2  # the same seed counts once it is large enough


def test_a_small_seed_is_an_object_where_it_stands_apart_in_height():
    # B is all boundary but for a 4-cell seed: too small for min_seed_px 10. With
    # small_seed_px it is an object when B lies lower than A by the step, else A grows over it.
    fg, bd = maps(SQUARE_A | SQUARE_B, SQUARE_B)
    bd[20:22, 27:29] = LOW
    for b_height, objects in ((0.02, 2), (0.045, 1)):
        heights = np.where(SQUARE_A, 0.05, np.where(SQUARE_B, b_height, 0.0)).astype(np.float32)
        masks = instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, heights=heights, small_seed_px=4, seed_step_m=0.015, small_seed_rule="height")
        assert len(masks) == objects and masks[0][SQUARE_A].all()
        assert_disjoint_masks(masks, (SIDE, SIDE))
        if objects == 2:  # B's seed grows through B's boundary cells as A's border does
            assert masks[1][20:22, 27:29].all() and not (masks[1] & ~SQUARE_B).any()
    # Without the option, or without heights, the small seed is no object, as before.
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8)) == 1
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, small_seed_px=4, small_seed_rule="height")) == 1
    # A seed under small_seed_px stays no object whatever its height.
    heights = np.where(SQUARE_A, 0.05, np.where(SQUARE_B, 0.02, 0.0)).astype(np.float32)
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, heights=heights, small_seed_px=5, small_seed_rule="height")) == 1


def test_a_small_seed_is_an_object_where_a_sure_contact_walls_it_off():
    # B is all boundary but for a 4-cell seed, too small for min_seed_px 10. With a sure contact
    # around it (0.95 over B, and on A's side of the A-B contact) it is an object of its own;
    # behind a doubtful one (0.5: a piece of A cut off by a stretch of boundary) A grows over it.
    for b_boundary, objects in ((HIGH, 2), (0.5, 1)):
        fg, bd = maps(SQUARE_A | SQUARE_B)
        bd[SQUARE_B] = b_boundary
        bd[10:30, 19] = b_boundary
        bd[20:22, 27:29] = LOW
        masks = instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, small_seed_px=4, seed_contact=0.7)
        assert len(masks) == objects and masks[0][SQUARE_A].all()
        assert_disjoint_masks(masks, (SIDE, SIDE))
        if objects == 2:
            assert masks[1][20:22, 27:29].all() and not (masks[1] & ~SQUARE_B).any()
        assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8)) == 1  # without the option, as before
    # The contact rule needs no heights, and a seed under small_seed_px stays no object.
    fg, bd = maps(SQUARE_A | SQUARE_B, SQUARE_B)
    bd[20:22, 27:29] = LOW
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, small_seed_px=5, seed_contact=0.7)) == 1
    with pytest.raises(ValueError, match="small_seed_rule"):
        instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, small_seed_px=4, small_seed_rule="colour")


def test_core_seeds_give_a_thin_sliver_its_own_object():
    # A two-cell-wide sliver beside square A lies within a cell of the contact everywhere:
    # the boundary leaves it no seed, the core head gives it one.
    sliver = np.zeros((SIDE, SIDE), bool)
    sliver[10:30, 20:22] = True
    contact = sliver.copy()
    contact[10:30, 19] = True  # the boundary band lies on both sides of the contact
    fg, bd = maps(SQUARE_A | sliver, contact)
    core = np.zeros((SIDE, SIDE), bool)
    core[11:29, 6:19] = True  # A's cells two cells from its outside, as core_target makes them
    core = np.where(sliver | core, HIGH, LOW).astype(np.float32)
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 3, 8)) == 1
    masks = instances_from_maps(fg, bd, 0.5, 0.5, 3, 8, core=core)
    assert len(masks) == 2 and sorted(int(m.sum()) for m in masks) == [40, 300]
    assert_disjoint_masks(masks, (SIDE, SIDE))
    assert any(np.array_equal(m, sliver) for m in masks) and any(np.array_equal(m, SQUARE_A) for m in masks)
    # Core groups under min_core_px are no seeds.
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 3, 8, core=core, min_core_px=41)) == 1


def test_an_isolated_small_seed_is_an_object():
    blob = np.zeros((SIDE, SIDE), bool)
    blob[33:37, 33:37] = True  # 16 cells, its seed 4 (the rim is boundary)
    fg, bd = maps(SQUARE_A | blob, blob)
    bd[34:36, 34:36] = LOW
    heights = np.where(SQUARE_A | blob, 0.05, 0.0).astype(np.float32)
    assert len(instances_from_maps(fg, bd, 0.5, 0.5, 10, 8)) == 1
    for rule in ("contact", "height"):
        masks = instances_from_maps(fg, bd, 0.5, 0.5, 10, 8, heights=heights, small_seed_px=4, small_seed_rule=rule)
        assert len(masks) == 2 and sorted(int(m.sum()) for m in masks) == [16, 300]


def test_an_object_under_min_area_px_is_dropped():
    blob = np.zeros((SIDE, SIDE), bool)
    blob[33:35, 33:36] = True  # 6 cells
    fg, bd = maps(SQUARE_A | blob)
    kept = instances(fg, bd, min_area_px=8)
    assert len(kept) == 1
    np.testing.assert_array_equal(kept[0], SQUARE_A)
    both = instances(fg, bd, min_area_px=6)
    assert sorted(int(m.sum()) for m in both) == [6, 300]


def test_no_foreground_or_no_seed_gives_no_masks():
    empty = instances(*maps(np.zeros((SIDE, SIDE), bool)))
    all_boundary = instances(*maps(SQUARE_A, np.ones((SIDE, SIDE), bool)))
    for masks in (empty, all_boundary):
        assert masks.shape == (0, SIDE, SIDE) and masks.dtype == np.bool_


def test_an_object_on_the_map_edge_keeps_its_edge_cells():
    # OpenCV's watershed marks the image border as a watershed line: those cells must come back.
    corner = np.zeros((SIDE, SIDE), bool)
    corner[0:10, 0:12] = True
    edge = np.zeros((SIDE, SIDE), bool)
    edge[25:40, 30:40] = True
    masks = instances(*maps(corner | edge))
    assert len(masks) == 2
    assert {frozenset(zip(*np.nonzero(m))) for m in masks} == {frozenset(zip(*np.nonzero(corner))), frozenset(zip(*np.nonzero(edge)))}


def test_every_foreground_cell_of_a_seeded_region_is_in_a_mask():
    band = np.zeros((SIDE, SIDE), bool)
    band[10:30, 18:22] = True  # a 4-cell band of one probability, as a blurry network gives it
    fg, bd = maps(SQUARE_A | SQUARE_B, band)
    bd[band] = 0.9
    masks = instances(fg, bd)
    assert len(masks) == 2
    np.testing.assert_array_equal(masks.any(axis=0), SQUARE_A | SQUARE_B)


def test_a_symmetric_boundary_band_splits_at_its_ridge():
    fg, bd = maps(SQUARE_A | SQUARE_B)
    bd[10:30, 17:23] = np.array([0.55, 0.8, 0.95, 0.95, 0.8, 0.55], np.float32)  # ridge on the contact (columns 19 | 20)
    masks = instances(fg, bd)
    assert len(masks) == 2
    left = min(masks, key=lambda m: np.flatnonzero(m.any(0))[0])
    assert np.flatnonzero(left.any(0)).max() in (19, 20)


# -- the segmenter -------------------------------------------------------------------------------------


class HeightRule(torch.nn.Module):
    """Stands in for the U-Net: foreground where the height plane is above 0.2, no boundary."""

    def forward(self, x):
        fg = torch.where(x[:, 0] > 0.2, 10.0, -10.0)
        return torch.stack([fg, torch.full_like(fg, -10.0)], dim=1)


def rule_segmenter(**options):
    segmenter = LearnedSegmenter(allow_random=True, config=SMALL, **options)
    segmenter.network = HeightRule()
    segmenter.config = SMALL  # the rule gives the two probability maps only, whatever weights are shipped
    return segmenter


def two_boxes():
    heights = np.zeros((100, 100), np.float32)
    heights[20:40, 20:40] = 0.05
    heights[60:75, 50:80] = 0.08
    return heights


@pytest.mark.skipif(SHIPPED.is_file(), reason="segmenter weights are shipped: the default loads them")
def test_without_weights_the_segmenter_says_how_to_train_them():
    with pytest.raises(CheckpointError, match="unveiler train-segmenter"):
        LearnedSegmenter()
    with pytest.raises(CheckpointError, match="unveiler train-segmenter"):
        make_segmenter("learned")


def test_a_missing_weights_file_says_how_to_train_them(tmp_path):
    missing = tmp_path / "nowhere.safetensors"
    with pytest.raises(CheckpointError, match=r"no segmenter weights at .*nowhere\.safetensors.*unveiler train-segmenter"):
        LearnedSegmenter(weights=missing)
    assert LearnedSegmenter(weights=missing, allow_random=True, config=SMALL).metadata == {"weights": "random initialisation"}


def test_a_damaged_weights_file_is_a_checkpoint_error(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="damaged"):
        LearnedSegmenter(weights=bad)


def test_another_components_checkpoint_is_refused():
    with pytest.raises((CheckpointError, PerceptionError), match="fcn-compact.safetensors"):
        LearnedSegmenter(weights="fcn-compact.safetensors")  # a shipped file of the action decoder


@pytest.mark.parametrize(
    "option, value, field",
    [
        ("fg_threshold", 0.0, "fg_threshold"),
        ("fg_threshold", 1.0, "fg_threshold"),
        ("boundary_threshold", 1.5, "boundary_threshold"),
        ("min_seed_px", 0, "min_seed_px"),
        ("min_area_px", 0, "min_area_px"),
        ("small_seed_px", 0, "small_seed_px"),
        ("seed_step_m", 0.0, "seed_step_m"),
        ("seed_contact", 1.0, "seed_contact"),
        ("small_seed_rule", "colour", "small_seed_rule"),
        ("core_threshold", 1.0, "core_threshold"),
        ("min_core_px", 0, "min_core_px"),
    ],
)
def test_bad_thresholds_are_named(option, value, field):
    with pytest.raises(ValueError, match=f"LearnedSegmenter.{field}"):
        LearnedSegmenter(allow_random=True, config=SMALL, **{option: value})


def test_an_untrained_segmenter_is_the_same_every_time_and_leaves_torchs_random_state():
    heights = two_boxes()
    before = torch.random.get_rng_state()
    first = LearnedSegmenter(allow_random=True, config=SMALL).probabilities(heights)
    assert torch.equal(torch.random.get_rng_state(), before)
    second = LearnedSegmenter(allow_random=True, config=SMALL).probabilities(heights)
    np.testing.assert_array_equal(first, second)
    assert first.shape == (2, 100, 100) and first.dtype == np.float32 and 0 <= first.min() and first.max() <= 1


def test_probabilities_mark_unknown_cells_as_background_and_boundary():
    heights = two_boxes()
    unknown = np.zeros(heights.shape, bool)
    unknown[25:30, 25:30] = True  # inside the first box
    unknown[90:, :] = True
    probs = LearnedSegmenter(allow_random=True, config=SMALL).probabilities(heights, unknown=unknown)
    assert (probs[0][unknown] == 0).all() and (probs[1][unknown] == 1).all()


def test_the_thread_option_leaves_torchs_setting_as_it_was():
    threads = torch.get_num_threads()
    LearnedSegmenter(allow_random=True, config=SMALL, threads=1).probabilities(two_boxes())
    assert torch.get_num_threads() == threads


def test_segment_finds_the_boxes_and_leaves_unknown_cells_out():
    heights = two_boxes()
    color = np.zeros((100, 100, 3), np.uint8)
    unknown = np.zeros(heights.shape, bool)
    unknown[28:32, 20:40] = True  # a strip across the first box: it falls into two pieces
    unknown[70:72, 60:62] = True  # a hole in the second
    masks = rule_segmenter().segment(heights, color, unknown)
    assert_disjoint_masks(masks, heights.shape)
    assert not (masks & unknown).any()
    top, bottom, second = np.zeros((3, 100, 100), bool)
    top[20:28, 20:40] = bottom[32:40, 20:40] = True
    second[60:75, 50:80] = True
    second &= ~unknown
    expected = {frozenset(np.flatnonzero(m)) for m in (top, bottom, second)}
    assert {frozenset(np.flatnonzero(m)) for m in masks} == expected
    assert len(rule_segmenter().segment(heights)) == 2  # all seen: two boxes


def test_an_untrained_segmenter_still_gives_disjoint_masks_off_unknown_cells():
    rng = np.random.default_rng(3)
    heights = (rng.random((100, 100)) * 0.1).astype(np.float32)
    color = rng.integers(0, 256, (100, 100, 3), dtype=np.uint8)
    unknown = rng.random((100, 100)) < 0.2
    segmenter = LearnedSegmenter(allow_random=True, config=SMALL, fg_threshold=0.01, boundary_threshold=0.99, min_area_px=1, min_seed_px=1)
    masks = segmenter.segment(heights, color, unknown)
    assert len(masks) > 0  # thresholds that let the random network's output through
    assert_disjoint_masks(masks, heights.shape)
    assert not (masks & unknown).any()


@pytest.mark.parametrize(
    "heightmap, color, unknown, message",
    [
        (np.zeros((4, 100, 100), np.float32), None, None, r"heightmap must be \(H, W\)"),
        (np.full((100, 100), np.nan, np.float32), None, None, "NaN or infinite"),
        (np.full((100, 100), np.inf, np.float32), None, None, "NaN or infinite"),
        (np.zeros((100, 100), np.float32), np.zeros((100, 100, 3), np.float32), None, "color must be"),
        (np.zeros((100, 100), np.float32), np.zeros((100, 99, 3), np.uint8), None, "color must be"),
        (np.zeros((100, 100), np.float32), np.zeros((100, 100), np.uint8), None, "color must be"),
        (np.zeros((100, 100), np.float32), None, np.zeros((100, 100), np.uint8), "unknown must be"),
        (np.zeros((100, 100), np.float32), None, np.zeros((50, 100), bool), "unknown must be"),
    ],
)
def test_bad_inputs_are_perception_errors(heightmap, color, unknown, message):
    segmenter = LearnedSegmenter(allow_random=True, config=SMALL)
    with pytest.raises(PerceptionError, match=message):
        segmenter.segment(heightmap, color, unknown)


# -- the registry ---------------------------------------------------------------------------------------


def test_segmenters_are_made_by_name():
    assert SEGMENTERS == ("learned", "depth") and DEFAULT_SEGMENTER in SEGMENTERS
    depth = make_segmenter("depth", min_area_px=5)
    assert isinstance(depth, DepthSegmenter) and depth.min_area_px == 5
    learned = make_segmenter("learned", allow_random=True, config=SMALL, min_area_px=4)
    assert isinstance(learned, LearnedSegmenter) and learned.min_area_px == 4
    assert isinstance(depth, Segmenter) and isinstance(learned, Segmenter)


def test_an_unknown_segmenter_name_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown segmenter 'mask-rcnn'; known: learned, depth"):
        make_segmenter("mask-rcnn")


def test_mask_sources_are_checked():
    assert MASK_SOURCES == ("true", "segmenter", "learned", "depth")
    assert [check_mask_source(name) for name in MASK_SOURCES] == list(MASK_SOURCES)
    with pytest.raises(ValueError, match="mask source must be one of true, segmenter, learned, depth, got 'sam'"):
        check_mask_source("sam")


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped segmenter weights")
@pytest.mark.parametrize(("scene", "visible", "target_seen"), [("case-2000000000", 5, True), ("case-2000050000", 10, False)])
def test_the_shipped_segmenter_finds_the_objects_of_the_example_scenes(scene, visible, target_seen):
    """The default segmenter on the committed exported scenes (one noisy top-down camera): about
    as many masks as the simulator saw objects, and the target seen exactly when it was."""
    from unveiler.perception.scenes import load_scene, observation_from_scene

    assert isinstance(make_segmenter(), LearnedSegmenter)
    obs, correct = observation_from_scene(load_scene(Path(__file__).resolve().parents[2] / "examples" / "scenes" / scene))
    assert abs(obs.n_objects - visible) <= 1 and (obs.target_index is not None) == target_seen and correct


def test_pieces_with_a_weak_border_merge_and_a_contact_keeps_two_objects():
    from unveiler.perception.learned_segmenter import merge_weak_borders

    labels = np.zeros((10, 12), np.int32)
    labels[2:8, 1:6], labels[2:8, 6:11] = 1, 2
    boundary = np.zeros((10, 12), np.float32)
    boundary[2:8, 5:7] = 0.35  # a doubtful border between the two pieces
    assert set(np.unique(merge_weak_borders(labels, boundary, 0.5))) == {0, 1}
    boundary[2:8, 5:7] = 0.9  # a contact the network is sure of
    assert set(np.unique(merge_weak_borders(labels, boundary, 0.5))) == {0, 1, 2}
    assert merge_weak_borders(np.zeros((4, 4), np.int32), np.zeros((4, 4), np.float32), 0.5).max() == 0
    with pytest.raises(ValueError, match="merge_threshold"):
        LearnedSegmenter(allow_random=True, merge_threshold=1.5)


def _vote_field(labels, centres, heights):
    """(3, H, W) votes that point each labelled cell at its label's (row, column, height)."""
    rows, cols = np.indices(labels.shape)
    votes = np.zeros((3, *labels.shape), np.float32)
    for value, (r, c, h) in centres.items():
        cells = labels == value
        votes[0][cells], votes[1][cells], votes[2][cells] = r - rows[cells], c - cols[cells], h - heights[cells]
    return votes


def test_pieces_whose_votes_agree_merge_and_an_object_lying_centred_on_another_does_not():
    from unveiler.perception.learned_segmenter import merge_agreeing_votes, vote_centres

    # A bottle seen from above, split by the boundary: the neck (label 2) inside the body (1).
    labels = np.ones((20, 20), np.int32)
    labels[8:12, 8:12] = 2
    heights = np.where(labels == 2, 0.20, 0.12).astype(np.float32)
    one_object = _vote_field(labels, {1: (9.5, 9.5, 0.13), 2: (9.5, 9.5, 0.13)}, heights)
    assert np.allclose(vote_centres(labels, one_object, heights)[2], (9.5, 9.5, 0.13))
    assert set(np.unique(merge_agreeing_votes(labels, one_object, heights, 3.0, 0.02))) == {1}
    # A box lying centred on a flat pack: the same centre across, 6 cm apart in height.
    two_objects = _vote_field(labels, {1: (9.5, 9.5, 0.12), 2: (9.5, 9.5, 0.20)}, heights)
    assert set(np.unique(merge_agreeing_votes(labels, two_objects, heights, 3.0, 0.02))) == {1, 2}
    # Side by side, the centres 4 cells apart across: two objects at 3 cells, one at 5.
    side = np.zeros((10, 12), np.int32)
    side[2:8, 1:6], side[2:8, 6:11] = 1, 2
    flat = np.full(side.shape, 0.05, np.float32)
    apart = _vote_field(side, {1: (4.5, 4.0, 0.05), 2: (4.5, 8.0, 0.05)}, flat)
    assert set(np.unique(merge_agreeing_votes(side, apart, flat, 3.0, 0.02))) == {0, 1, 2}
    assert set(np.unique(merge_agreeing_votes(side, apart, flat, 5.0, 0.02))) == {0, 1}
    # Pieces that do not touch are never merged, however their votes agree.
    gap = side.copy()
    gap[:, 6] = 0
    assert set(np.unique(merge_agreeing_votes(gap, _vote_field(gap, {1: (4.5, 6, 0.05), 2: (4.5, 6, 0.05)}, flat), flat, 3.0, 0.02))) == {0, 1, 2}


def test_instances_from_maps_merges_agreeing_pieces_only_with_votes():
    body, band = np.zeros((10, 12), bool), np.zeros((10, 12), bool)
    body[2:8, 1:11], band[2:8, 5:7] = True, True
    fg, bd = maps(body, band)
    heights = np.where(fg > 0.5, 0.05, 0.0).astype(np.float32)
    split = instances_from_maps(fg, bd, 0.5, 0.3, 3, 4, heights=heights)
    assert len(split) == 2
    labels = np.zeros(fg.shape, np.int32)
    for k, mask in enumerate(split):
        labels[mask] = k + 1
    votes = _vote_field(labels, {1: (4.5, 5.5, 0.05), 2: (4.5, 5.5, 0.05)}, heights)
    merged = instances_from_maps(fg, bd, 0.5, 0.3, 3, 4, heights=heights, votes=votes, vote_merge_px=3.0, vote_merge_m=0.02)
    assert len(merged) == 1 and np.array_equal(merged[0], split.any(axis=0))


@pytest.mark.parametrize("option, value", [("vote_merge_px", -1.0), ("vote_merge_m", -0.01), ("vote_merge_px", "none"), ("vote_merge_m", None)])
def test_bad_vote_agreements_are_named(option, value):
    with pytest.raises(ValueError, match=option):
        LearnedSegmenter(allow_random=True, **{option: value})


def test_a_segmenter_with_a_vote_head_gives_votes_and_none_in_unknown_cells(tmp_path):
    untrained = tmp_path / "none.safetensors"
    segmenter = LearnedSegmenter(weights=untrained, allow_random=True, config=SegmenterNetConfig(widths=(4, 8), vote_head=True))
    heights = np.zeros((30, 30), np.float32)
    heights[5:15, 5:15] = 0.05
    unknown = np.zeros((30, 30), bool)
    unknown[:, :4] = True
    probs, votes = segmenter.maps(heights, None, unknown)
    assert probs.shape == (2, 30, 30) and votes is not None and votes.shape == (3, 30, 30)
    assert (votes[:, unknown] == 0).all() and np.isfinite(votes).all()
    assert np.array_equal(segmenter.probabilities(heights, None, unknown), probs)
    assert LearnedSegmenter(weights=untrained, allow_random=True, config=SegmenterNetConfig(widths=(4, 8))).maps(heights)[1] is None


def test_a_chain_of_agreeing_neighbours_does_not_join_objects_whose_centres_are_apart():
    from unveiler.perception.learned_segmenter import merge_agreeing_votes

    # Three pieces in a row whose centres step 2.5 cells each: the middle one agrees with both
    # neighbours, but once it has joined the closer one, the joined object's centre and the
    # third piece's lie farther apart than 3 cells.
    labels = np.zeros((6, 15), np.int32)
    labels[1:5, 0:5], labels[1:5, 5:10], labels[1:5, 10:15] = 1, 2, 3
    flat = np.full(labels.shape, 0.05, np.float32)
    votes = _vote_field(labels, {1: (2.5, 5.0, 0.05), 2: (2.5, 7.4, 0.05), 3: (2.5, 10.0, 0.05)}, flat)
    merged = merge_agreeing_votes(labels, votes, flat, 3.0, 0.02)
    assert set(np.unique(merged)) == {0, 1, 3} and (merged[labels == 2] == 1).all()


def test_a_relative_agreement_keeps_two_small_neighbours_apart_and_merges_a_large_objects_pieces():
    from unveiler.perception.learned_segmenter import merge_agreeing_votes

    # Two 5 x 5 objects side by side whose votes, pulled toward each other, lie 4 cells apart:
    # within 5 cells, but more than half the radius of a disc of 25 cells (2.8 cells).
    small = np.zeros((7, 12), np.int32)
    small[1:6, 1:6], small[1:6, 6:11] = 1, 2
    flat = np.full(small.shape, 0.05, np.float32)
    pulled = _vote_field(small, {1: (3.0, 4.0, 0.05), 2: (3.0, 8.0, 0.05)}, flat)
    assert set(np.unique(merge_agreeing_votes(small, pulled, flat, 5.0, 0.02))) == {0, 1}
    assert set(np.unique(merge_agreeing_votes(small, pulled, flat, 5.0, 0.02, max_rel=0.5))) == {0, 1, 2}
    # Two pieces of a 20 x 20 object whose votes lie 3 cells apart: half the radius of a disc
    # of the larger piece's 200 cells is 4.0.
    large = np.zeros((22, 22), np.int32)
    large[1:21, 1:11], large[1:21, 11:21] = 1, 2
    flat = np.full(large.shape, 0.05, np.float32)
    near = _vote_field(large, {1: (10.5, 9.5, 0.05), 2: (10.5, 12.5, 0.05)}, flat)
    assert set(np.unique(merge_agreeing_votes(large, near, flat, 5.0, 0.02, max_rel=0.5))) == {0, 1}
    with pytest.raises(ValueError, match="vote_merge_rel"):
        LearnedSegmenter(allow_random=True, vote_merge_rel=-0.5)
