"""The depth segmenter and the mask precision / recall that measure it."""

import numpy as np
import pytest

from unveiler.perception.camera import PerceptionError
from unveiler.perception.segmentation import DepthSegmenter, Segmenter, mask_iou, mask_precision_recall
from unveiler.synthetic import observe, random_scene


def boxes_heightmap(boxes):
    """(100, 100) heightmap of axis-aligned boxes (r0, c0, r1, c1, height) drawn in order, and
    their visible masks."""
    heights = np.zeros((100, 100), np.float32)
    owner = np.full((100, 100), -1)
    for i, (r0, c0, r1, c1, h) in enumerate(boxes):
        heights[r0:r1, c0:c1] = h
        owner[r0:r1, c0:c1] = i
    return heights, np.stack([owner == i for i in range(len(boxes))])


def test_separate_objects_and_a_stacked_one_are_split_by_height():
    # Two apart, and a 3 cm box lying on a 6 cm one: the 3 cm jump separates them.
    heights, truth = boxes_heightmap([(10, 10, 30, 30, 0.05), (60, 60, 80, 90, 0.03), (40, 10, 60, 40, 0.06), (45, 15, 55, 30, 0.09)])
    masks = DepthSegmenter().segment(heights)
    result = mask_precision_recall(masks, truth)
    assert result["precision"] == result["recall"] == 1.0 and result["mean_iou"] > 0.85
    assert not np.any(masks.sum(0) > 1)  # no cell in two masks
    assert isinstance(DepthSegmenter(), Segmenter)


def test_flush_objects_of_one_height_merge_as_documented():
    heights, truth = boxes_heightmap([(20, 20, 40, 40, 0.05), (20, 40, 40, 60, 0.05)])
    masks = DepthSegmenter().segment(heights)
    assert len(masks) == 1 and mask_precision_recall(masks, truth)["recall"] == 0.0


def test_synthetic_scenes_segment_as_the_renderer_drew_them():
    results = [
        mask_precision_recall(DepthSegmenter().segment(o.heightmap), o.masks) for o in (observe(*random_scene(np.random.default_rng(s), 8)) for s in range(10))
    ]
    assert np.mean([r["precision"] for r in results]) > 0.9 and np.mean([r["recall"] for r in results]) > 0.9


def test_an_empty_table_has_no_masks_and_bad_input_is_named():
    assert DepthSegmenter().segment(np.zeros((50, 50), np.float32)).shape == (0, 50, 50)
    with pytest.raises(PerceptionError, match="NaN"):
        DepthSegmenter().segment(np.full((10, 10), np.nan, np.float32))
    with pytest.raises(PerceptionError, match="\\(H, W\\)"):
        DepthSegmenter().segment(np.zeros((2, 10, 10), np.float32))
    with pytest.raises(ValueError, match="edge_step"):
        DepthSegmenter(edge_step=0)


def test_precision_and_recall_count_one_to_one_matches():
    a = np.zeros((3, 10, 10), bool)
    a[0, :5, :5] = a[1, 5:, 5:] = a[2, :2, 8:] = True
    truth = a[:2].copy()
    truth[1, 5, 5] = False  # IoU 24/25 with prediction 1
    result = mask_precision_recall(a, truth)
    assert (result["true_positives"], result["precision"], result["recall"]) == (2, 2 / 3, 1.0)
    assert mask_iou(a[:1], truth[1:]).item() == 0.0
    assert mask_precision_recall(np.zeros((0, 10, 10), bool), truth)["recall"] == 0.0
