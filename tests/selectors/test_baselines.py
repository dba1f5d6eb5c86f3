import numpy as np

from tests.fakes import observation_from_boxes, square
from unveiler import make_selector

T, A, B, C = (50, 50), (50, 58), (50, 88), (38, 50)


def test_proximity_removes_the_nearest_obstacle():
    # A's mask is 2 px from the target's, C's 6 px, B's 32 px.
    obs = observation_from_boxes([square(T), square(B), square(A), square(C)], target=0)
    sel = make_selector("proximity").select(obs)
    assert sel.index == 2 and sel.info["rule"] == "nearest_to_target"
    assert sel.scores[0] == np.inf and sel.probs[0] == 0
    assert sel.probs[2] > sel.probs[3] > sel.probs[1]


def test_proximity_with_hidden_target_uses_the_prior():
    obs = observation_from_boxes([square(B), square(A), square(C)], target=None, prior=(20.0, 50.0))
    sel = make_selector("proximity").select(obs)
    assert sel.index == 2 and sel.info["rule"] == "nearest_to_prior"


def test_proximity_grasps_an_isolated_target():
    obs = observation_from_boxes([square(T), square(B)], target=0)
    assert make_selector("proximity").select(obs).index == 0


def test_random_is_uniform_seeded_and_order_free():
    obs = observation_from_boxes([square(T), square(A), square(B), square(C)], target=0)
    first = make_selector("random", seed=3)
    picks = [first.select(obs).index for _ in range(3)]
    assert len(set(picks)) == 1  # the same state gives the same pick
    assert make_selector("random", seed=3).select(obs).index == picks[0]
    assert np.allclose(first.select(obs).probs, 0.25)
    by_seed = {make_selector("random", seed=s).select(obs).index for s in range(40)}
    assert by_seed == {0, 1, 2, 3}
