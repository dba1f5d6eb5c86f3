import numpy as np
import pytest

from tests.fakes import rect_mask
from unveiler.perception import (
    PerceptionError,
    boundary_distance,
    dilate_mask,
    mask_areas,
    mask_bboxes,
    mask_centroids,
    mask_contours,
    masks_from_labels,
)


def test_masks_from_labels():
    labels = np.full((10, 10), -1, dtype=np.int32)
    labels[0:2, 0:2] = 5
    labels[5:9, 5:9] = 2
    labels[9, 9] = 7  # a one-pixel sliver
    masks, ids = masks_from_labels(labels, min_area=2)
    assert ids.tolist() == [2, 5] and masks.shape == (2, 10, 10)
    assert masks[0].sum() == 16 and masks[1].sum() == 4
    with pytest.raises(PerceptionError, match="integer"):
        masks_from_labels(labels.astype(float))


def test_geometry_of_rectangles():
    masks = np.stack([rect_mask(10, 20, 14, 30), rect_mask(0, 0, 1, 1)])
    assert mask_areas(masks).tolist() == [40, 1]
    assert np.allclose(mask_centroids(masks), [[11.5, 24.5], [0.0, 0.0]])
    assert mask_bboxes(masks).tolist() == [[10, 20, 14, 30], [0, 0, 1, 1]]
    assert mask_bboxes(np.zeros((1, 5, 5), dtype=bool)).tolist() == [[-1, -1, -1, -1]]
    with pytest.raises(PerceptionError, match="bool"):
        mask_areas(np.zeros((2, 5, 5), dtype=np.uint8))


def test_boundary_distance_at_edges_and_centre():
    shape = (100, 100)
    assert boundary_distance((0, 50), shape) == 0.5
    assert boundary_distance((99, 50), shape) == 0.5
    assert boundary_distance((49.5, 49.5), shape) == 50.0
    assert boundary_distance((30, 95), shape) == 4.5
    assert boundary_distance(np.array([[0, 0], [10, 20]]), shape).tolist() == [0.5, 10.5]


def test_contours_and_dilation():
    mask = rect_mask(10, 10, 15, 15, shape=(30, 30))
    contour = mask_contours(mask)
    assert len(contour) == 16  # the ring of a 5 x 5 square
    assert {tuple(p) for p in contour} >= {(10, 10), (14, 14), (10, 14)}
    assert (12, 12) not in {tuple(p) for p in contour}
    grown = dilate_mask(mask, 2)
    assert grown[8, 12] and grown[12, 16] and not grown[7, 12] and not grown[8, 8]
    assert mask_contours(np.zeros((5, 5), dtype=bool)).shape == (0, 2)
