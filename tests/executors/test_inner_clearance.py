"""The decoder's collision check with the fingers grown toward each other
(``FCNExecutor(inner_clearance=)``): a start passes only when the cells just inside each
finger's inner face are clear too."""

import numpy as np
import pytest

from unveiler.core.geometry import GripperSpec
from unveiler.core.types import Observation
from unveiler.core.validation import OptionError
from unveiler.executors import fcn
from unveiler.executors.fcn import FCNExecutor, _grown_inward
from unveiler.executors.footprints import FingerGeometry, StackedCollisionCheck, StackedFingers, collision_check, layout_margin
from unveiler.perception.rotation import rotated_scene
from unveiler.synthetic import observe, random_scene

SPEC = GripperSpec()
PIXEL = 0.005
MARGIN = 0.005


def boxes_observation() -> Observation:
    """(100, 100) metres: a dozen boxes, some below the grasp height, most above it."""
    rng = np.random.default_rng(5)
    heights = np.zeros((100, 100), dtype=np.float32)
    for _ in range(12):
        r, c = rng.integers(5, 90, size=2)
        heights[r : r + rng.integers(3, 12), c : c + rng.integers(3, 12)] = rng.choice([0.012, 0.03, 0.09])
    return Observation(heightmap=heights, masks=(heights > 0)[None], target_reference=np.full((4, 4), 0.03, np.float32), target_prior_px=(50.0, 50.0))


def all_starts(obs: Observation, width: float) -> StackedFingers:
    """Every start in view of ``obs``'s bins, each at aperture ``width`` metres."""
    geometry = FingerGeometry.of(SPEC, PIXEL, MARGIN)
    starts = fcn._in_view(obs.shape, rotated_scene(obs).nearest.shape[-1], layout_margin(geometry)).starts
    inner, outer = geometry.finger_rows(np.full(starts.at.shape, width, np.float32))
    return StackedFingers(geometry, starts, inner, outer)


@pytest.mark.parametrize("clearance, cells", [(0.005, 1), (0.006, 2), (0.01, 2)])
def test_grown_fingers_are_each_bins_check_with_the_inner_rows_moved_in(clearance, cells):
    obs = boxes_observation()
    scene = rotated_scene(obs)
    fingers = all_starts(obs, 0.06)
    stacked = StackedCollisionCheck(scene.nearest, obs.shape, fingers.geometry, SPEC, MARGIN)
    plain, grown = stacked.free(fingers), stacked.free(_grown_inward(fingers, clearance, PIXEL))
    assert np.all(plain[grown]) and np.count_nonzero(plain & ~grown) > 0
    bounds = fingers.starts.bounds
    for k, at in enumerate(fcn._starts_in_view(obs.shape)):
        inner, outer = fingers.inner[bounds[k] : bounds[k + 1]], fingers.outer[bounds[k] : bounds[k + 1]]
        expected = collision_check(scene, k, fingers.geometry, SPEC, MARGIN).free(inner - cells, outer, at)
        assert np.array_equal(grown[bounds[k] : bounds[k + 1]], expected), k


def test_no_clearance_is_the_same_fingers_and_the_rows_between_never_pass_the_centre():
    obs = boxes_observation()
    narrow = all_starts(obs, SPEC.aperture_min)
    assert _grown_inward(narrow, 0.0, PIXEL) is narrow
    grown = _grown_inward(narrow, 0.05, PIXEL)
    assert grown.inner.min() == 0 and np.array_equal(grown.outer, narrow.outer)


def test_the_executor_vetoes_more_with_a_clearance_and_names_a_bad_one():
    plain, cleared = FCNExecutor(), FCNExecutor(inner_clearance=0.005)
    changed = 0
    for seed in range(4):
        obs = observe(*random_scene(np.random.default_rng(seed), 10))
        for index in range(obs.n_objects):
            a, b = plain.plan(obs, index), cleared.plan(obs, index)
            if "vetoed_fraction" in a.info and "vetoed_fraction" in b.info:
                assert b.info["vetoed_fraction"] >= a.info["vetoed_fraction"]
            changed += a.grasp != b.grasp
            assert b.info["inner_clearance_m"] == 0.005 and "inner_clearance_m" not in a.info
    assert changed > 0
    with pytest.raises(OptionError, match="inner_clearance"):
        FCNExecutor(inner_clearance=-0.001)
