import numpy as np
import pytest

from unveiler import GripperSpec
from unveiler.executors.footprints import CollisionCheck, FingerGeometry
from unveiler.perception import pad_for_rotation, rotate_to_bin

SPEC = GripperSpec()
PIXEL = 0.005


def brute_force_free(rot_heights, rot_inside, geometry, inner, outer, r, c, margin=0.005):
    """The footprint test for one start, cell by cell."""
    g, p = geometry, rot_heights.shape[0]

    def cells(rows, cols):
        return [(r + dr, c + dc) for dr in range(rows[0], rows[1] + 1) for dc in range(cols[0], cols[1] + 1)]

    def value(image, cell, outside):
        rr, cc = cell
        return image[rr, cc] if 0 <= rr < p and 0 <= cc < p else outside

    grown_cols = (g.pad_cols[0] - g.grow, g.pad_cols[1] + g.grow)
    for rows in ((-outer - g.grow, -inner - 1), (inner + 1, outer + g.grow)):
        if any(value(rot_heights, cell, 0.0) > SPEC.grasp_height - margin for cell in cells(rows, grown_cols)):
            return False
    palm = cells((-g.palm_rows, g.palm_rows), (-g.palm_cols, g.palm_cols))
    if any(value(rot_heights, cell, 0.0) > SPEC.grasp_height + SPEC.finger_length for cell in palm):
        return False
    for cols in (g.pad_cols, g.end_cols):
        for rows in ((-outer, -inner - 1), (inner + 1, outer)):
            if not all(value(rot_inside, cell, False) for cell in cells(rows, cols)):
                return False
    return True


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    heights = np.zeros((100, 100), dtype=np.float32)
    for _ in range(10):
        r, c = rng.integers(5, 90, size=2)
        heights[r : r + rng.integers(3, 12), c : c + rng.integers(3, 12)] = rng.choice([0.012, 0.03, 0.09])
    padded, _ = pad_for_rotation(heights)
    inside, _ = pad_for_rotation(np.ones((100, 100), dtype=bool))
    return padded, inside


@pytest.mark.parametrize("k", [0, 3, 8])
def test_per_start_apertures_match_cell_by_cell_footprints(scene, k):
    padded, inside = scene
    geometry = FingerGeometry.of(SPEC, PIXEL, 0.005)
    rot_heights, rot_inside = rotate_to_bin(padded, k), rotate_to_bin(inside, k)
    check = CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005)
    rng = np.random.default_rng(k)
    apertures = rng.uniform(SPEC.aperture_min, SPEC.aperture_max, size=rot_heights.shape).astype(np.float32)
    inner, outer = geometry.finger_rows(apertures)
    free = check.free(inner, outer)
    assert 0 < free.mean() < 1
    for r, c in rng.integers(0, rot_heights.shape[0], size=(150, 2)):
        expected = brute_force_free(rot_heights, rot_inside, geometry, int(inner[r, c]), int(outer[r, c]), r, c)
        assert free[r, c] == expected, (r, c)
    # One shared aperture gives the same answer as a constant per-start map.
    i, o = geometry.finger_rows(0.05)
    assert np.array_equal(check.free(i, o), check.free(np.full_like(inner, i), np.full_like(outer, o)))


def test_finger_rows_agree_for_numbers_and_arrays():
    geometry = FingerGeometry.of(SPEC, PIXEL, 0.005)
    widths = np.linspace(SPEC.aperture_min, SPEC.aperture_max, 97)
    inner, outer = geometry.finger_rows(widths.astype(np.float32))
    for w, i, o in zip(widths, inner, outer):
        assert geometry.finger_rows(float(np.float32(w))) == (i, o)  # a float32 map rounds like its numbers
        assert i * PIXEL < w / 2 + 1e-9 and (o - i) * PIXEL >= SPEC.finger_thickness - PIXEL


def test_aperture_beyond_the_gripper_is_an_error(scene):
    padded, _ = scene
    geometry = FingerGeometry.of(SPEC, PIXEL, 0.005)
    check = CollisionCheck(rotate_to_bin(padded, 0), 0, (100, 100), geometry, SPEC, 0.005)
    with pytest.raises(ValueError, match="finger rows"):
        check.free(*geometry.finger_rows(0.5))
    with pytest.raises(ValueError, match="not padded"):
        CollisionCheck(np.zeros((50, 50)), 0, (100, 100), geometry, SPEC, 0.005)


def test_finger_sweep_hits_count_the_cells_under_the_fingers_path():
    from unveiler.executors.footprints import finger_sweep_hits

    geometry = FingerGeometry.of(GripperSpec(), 0.005, 0.005)
    inner, outer = geometry.finger_rows(0.05)
    cells = np.zeros((144, 144), dtype=bool)
    cells[70, 80] = True
    hits = finger_sweep_hits(cells, geometry, inner, outer)
    lo, hi = geometry.swept_cols
    # A start at (r, c) sweeps rows r +- (inner+1 .. outer) over columns c+lo .. c+hi.
    for r, c in [(70 - inner - 1, 80 - hi), (70 + outer, 80 - lo), (70 - outer, 80)]:
        assert hits[r, c] == 1, (r, c)
    for r, c in [(70, 80), (70 - inner, 80), (70 - outer - 1, 80), (70 + inner + 1, 80 - hi - 1), (70 + inner + 1, 80 - lo + 1)]:
        assert hits[r, c] == 0, (r, c)
    at = np.array([(70 - inner - 1) * 144 + 80 - hi, 70 * 144 + 80], dtype=np.int32)
    assert finger_sweep_hits(cells, geometry, np.full(2, inner), np.full(2, outer), at).tolist() == [1, 0]


@pytest.mark.parametrize("k, band", [(0, (0, 5)), (3, (60, 64)), (8, (130, 144)), (11, (70, 70))])
def test_a_band_of_rows_gives_those_rows_of_the_whole_maps_sums(scene, k, band):
    """The analytic planner tests only the rows that can capture the object: the sums over a
    band of anchor rows are the whole map's on those rows, with and without ``at``."""
    from unveiler.executors.footprints import BoxSums

    padded, _ = scene
    geometry = FingerGeometry.of(SPEC, PIXEL, 0.005)
    rot_heights = rotate_to_bin(padded, k)
    whole = CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005)
    part = CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005, anchor_rows=band)
    first, stop = band
    inner, outer = geometry.finger_rows(0.06)
    assert np.array_equal(part.descent_hits(inner, outer), whole.descent_hits(inner, outer)[first:stop])
    assert np.array_equal(part.fingers_inside(inner, outer), whole.fingers_inside(inner, outer)[first:stop])
    at = np.arange(first * 144, stop * 144)[::7]
    assert np.array_equal(part.free(inner, outer, at), whole.free(inner, outer, at))
    occupied = rot_heights > SPEC.grasp_height
    for rows, cols in [((-inner, inner), geometry.end_cols), ((inner + 1, outer), geometry.swept_cols)]:
        assert np.array_equal(BoxSums(occupied, geometry.margin, band).box(rows, cols), BoxSums(occupied, geometry.margin).box(rows, cols)[first:stop])
        assert np.array_equal(BoxSums(occupied, geometry.margin).box(rows, cols, band), BoxSums(occupied, geometry.margin).box(rows, cols)[first:stop])
    with pytest.raises(ValueError, match="outside the rows"):
        part.free(inner, outer, np.array([(stop + 1) * 144]))
    with pytest.raises(ValueError, match="not a range of rows"):
        BoxSums(occupied, geometry.margin, (10, 5))
