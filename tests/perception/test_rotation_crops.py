import math

import numpy as np
import pytest

from tests.fakes import rect_mask
from unveiler.perception import (
    PerceptionError,
    object_crops,
    pad_for_rotation,
    padded_size,
    placed_target,
    rotate_all_bins,
    rotate_from_bin,
    rotate_to_bin,
    target_crop,
    unrotate_score_maps,
)


def test_padded_size_is_the_papers_144():
    assert padded_size((100, 100)) == 144
    padded, padding = pad_for_rotation(np.ones((100, 100), dtype=np.float32))
    assert padded.shape == (144, 144) and (padding.top, padding.left) == (22, 22)
    assert padded.sum() == 100 * 100 and np.array_equal(padding.crop(padded), np.ones((100, 100)))
    with pytest.raises(PerceptionError, match="smaller"):
        pad_for_rotation(np.ones((100, 100)), size=90)


def test_push_direction_lands_on_plus_col():
    # A marker in world direction theta_k from the centre appears at +col after rotate_to_bin(k).
    p = 144
    centre = (p - 1) / 2
    for k in range(16):
        theta = k * math.pi / 8
        image = np.zeros((p, p), dtype=np.float32)
        r = int(round(centre - 40 * math.sin(theta)))  # rows grow toward -y
        c = int(round(centre + 40 * math.cos(theta)))
        image[r - 1 : r + 2, c - 1 : c + 2] = 1.0
        rotated = rotate_to_bin(image, k, interpolation="linear")
        rr, cc = np.unravel_index(np.argmax(rotated), rotated.shape)
        assert abs(rr - centre) <= 2 and abs(cc - (centre + 40)) <= 2, k


def test_multiples_of_90_degrees_are_exact():
    rng = np.random.default_rng(0)
    image = rng.random((144, 144)).astype(np.float32)
    for k in (0, 4, 8, 12):
        assert np.array_equal(rotate_from_bin(rotate_to_bin(image, k), k), image)
    assert np.array_equal(rotate_to_bin(image, 4), np.rot90(image, k=-1))


def test_round_trip_keeps_the_heightmap_region():
    # A smooth map survives rotate -> unrotate for every bin, up to interpolation error.
    rows, cols = np.indices((100, 100))
    heightmap = (0.05 * np.sin(rows / 15.0) * np.cos(cols / 11.0) + 0.05).astype(np.float32)
    padded, padding = pad_for_rotation(heightmap)
    for k in range(16):
        back = padding.crop(rotate_from_bin(rotate_to_bin(padded, k, "linear"), k, "linear"))
        assert np.abs(back - heightmap)[2:-2, 2:-2].max() < 0.004, k


def test_score_maps_unrotate_per_bin_and_keep_minus_inf():
    rotated = np.full((16, 144, 144), -np.inf, dtype=np.float32)
    rotated[:, 60:80, 60:80] = 1.0
    rotated[3, 71, 100] = 5.0
    back = unrotate_score_maps(rotated, fill=-np.inf)
    assert back.shape == (16, 144, 144)
    assert np.isneginf(back[:, 0, 0]).all() and not np.isnan(back).any()
    stack = rotate_all_bins(np.ones((144, 144), dtype=np.float32))
    assert stack.shape == (16, 144, 144)
    with pytest.raises(PerceptionError, match=r"\(16, P, P\)"):
        unrotate_score_maps(np.zeros((8, 144, 144)))


def test_object_crops_frame_and_centred():
    heightmap = np.zeros((100, 100), dtype=np.float32)
    masks = np.stack([rect_mask(10, 10, 20, 20), rect_mask(60, 70, 66, 76)])
    heightmap[masks[0]] = 0.04
    heightmap[masks[1]] = 0.08
    frame = object_crops(heightmap, masks)
    assert frame.shape == (2, 144, 144)
    assert np.isclose(frame[0].sum(), 100 * 0.04) and frame[0, 22 + 15, 22 + 15] == np.float32(0.04)
    assert frame[1, 22 + 15, 22 + 15] == 0  # other objects are blanked
    centred = object_crops(heightmap, masks, size=48, mode="centred", window_px=48)
    assert centred.shape == (2, 48, 48)
    assert centred[1, 24, 24] == np.float32(0.08) and np.isclose(centred[1].sum(), 36 * 0.08)
    with pytest.raises(PerceptionError, match="mode"):
        object_crops(heightmap, masks, mode="zoom")


def test_target_crop_keeps_scale_or_shrinks_to_fit():
    small = np.full((10, 20), 0.05, dtype=np.float32)
    crop = target_crop(small, size=144)
    assert crop.shape == (144, 144) and np.isclose(crop.sum(), small.sum())
    large = np.full((300, 150), 0.05, dtype=np.float32)
    crop = target_crop(large, size=144)
    assert crop.shape == (144, 144) and (crop > 0).sum() == 144 * 72
    with pytest.raises(PerceptionError):
        target_crop(np.zeros((0, 4)))


def test_placed_target_puts_the_reference_where_the_target_is():
    reference = np.zeros((5, 3), dtype=np.float32)
    reference[2, 1] = 0.07  # the reference's centre cell
    frame = placed_target(reference, (100, 100), (40.0, 61.0), size=100)
    assert frame.shape == (100, 100) and frame[40, 61] == np.float32(0.07) and np.count_nonzero(frame) == 1
    # In the object crops' layout: a 144 frame pads the heightmap by 22 on each side.
    assert placed_target(reference, (100, 100), (40.0, 61.0), size=144)[62, 83] == np.float32(0.07)
    # Near the edge the part outside the heightmap is dropped.
    edge = placed_target(np.full((9, 9), 0.05, dtype=np.float32), (100, 100), (0.0, 99.0), size=100)
    assert np.count_nonzero(edge) == 5 * 5 and edge[0, 99] == np.float32(0.05)
    with pytest.raises(PerceptionError, match="reference"):
        placed_target(np.zeros((0, 3)), (100, 100), (50.0, 50.0))
