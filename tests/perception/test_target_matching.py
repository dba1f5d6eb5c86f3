"""Target matching: which mask is the target, from its reference and a prior location."""

import numpy as np
import pytest

from tests.fakes import observation_from_boxes
from unveiler.perception.camera import PerceptionError
from unveiler.perception.target_matching import TargetMatcher, TargetTracker

REFERENCE = np.full((8, 8), 0.05, np.float32)  # the fake observations' target: 8 x 8 px, 5 cm


def test_the_visible_target_is_told_from_neighbours_and_occluders():
    # 0: the target, partly covered by 1 (taller: it lies on it); 2: same height, elsewhere.
    obs = observation_from_boxes([(40, 40, 48, 44), (40, 44, 48, 52), (70, 70, 78, 78)], target=0, heights=[0.05, 0.09, 0.05], prior=(43.5, 43.5))
    scores = TargetMatcher().scores(obs.heightmap, obs.masks, REFERENCE, obs.target_prior_px)
    assert np.argmax(scores) == 0 and scores[0] > 0.9 and scores[1] < 0.3 and scores[2] < 0.01
    assert TargetMatcher().match(obs.heightmap, obs.masks, REFERENCE, obs.target_prior_px) == 0


def test_a_hidden_target_matches_nothing():
    # The prior lies under a 9 cm object: that is what covers the target, not the target.
    obs = observation_from_boxes([(38, 38, 50, 50), (70, 70, 78, 78)], target=None, heights=[0.09, 0.05], prior=(43.5, 43.5))
    assert TargetMatcher().match(obs.heightmap, obs.masks, REFERENCE, obs.target_prior_px) is None


def test_the_height_tolerance_grows_with_a_tall_target():
    # A 20 cm target whose top is hidden shows its side 4 cm lower; 2 cm of absolute tolerance
    # alone would reject it, a fifth of its height does not. A 5 cm target keeps the 2 cm.
    tall = np.full((8, 8), 0.20, np.float32)
    obs = observation_from_boxes([(40, 40, 48, 44), (70, 70, 78, 78)], target=0, heights=[0.16, 0.20], prior=(43.5, 43.5))
    assert TargetMatcher().match(obs.heightmap, obs.masks, tall, obs.target_prior_px) == 0
    assert TargetMatcher(height_tolerance_rel=0.0).match(obs.heightmap, obs.masks, tall, obs.target_prior_px) is None
    low = observation_from_boxes([(40, 40, 48, 44)], target=0, heights=[0.04], prior=(43.5, 43.5))
    scores = [TargetMatcher(height_tolerance_rel=r).scores(low.heightmap, low.masks, REFERENCE, low.target_prior_px)[0] for r in (0.2, 0.0)]
    assert scores[0] == pytest.approx(scores[1]) and scores[0] == pytest.approx(np.exp(-0.01 / 0.02), rel=0.01)
    with pytest.raises(ValueError, match="height_tolerance_rel"):
        TargetMatcher(height_tolerance_rel=-0.1)


def test_the_tracker_follows_the_target_as_its_prior_drifts():
    tracker = TargetTracker(prior_px=(44.0, 44.0))
    first = observation_from_boxes([(40, 40, 48, 48), (70, 70, 78, 78)], target=0)
    assert tracker.update(first.heightmap, first.masks, REFERENCE) == 0 and tracker.prior_px == pytest.approx((43.5, 43.5))
    moved = observation_from_boxes([(70, 70, 78, 78), (42, 42, 50, 50)], target=1)  # pushed 2 px
    assert tracker.update(moved.heightmap, moved.masks, REFERENCE) == 1 and tracker.prior_px == pytest.approx((45.5, 45.5))


def test_bad_inputs_are_named():
    obs = observation_from_boxes([(40, 40, 48, 48)], target=0)
    with pytest.raises(PerceptionError, match="target reference"):
        TargetMatcher().scores(obs.heightmap, obs.masks, np.zeros((8, 8), np.float32), (44, 44))
    with pytest.raises(PerceptionError, match="masks must be bool"):
        TargetMatcher().scores(obs.heightmap, obs.masks.astype(np.uint8), REFERENCE, (44, 44))
