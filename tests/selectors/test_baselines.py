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


def test_target_selector_goes_for_the_target_or_what_covers_it():
    # The "No SRE" ablation: the target whenever it is visible, however crowded.
    obs = observation_from_boxes([square(A), square(T), square(C)], target=1)
    sel = make_selector("target").select(obs)
    assert sel.index == 1 and sel.probs.tolist() == [0.0, 1.0, 0.0] and sel.info["rule"] == "target"
    # Hidden: the mask under the prior; with none there, the mask nearest to it (C is 9 px up).
    covered = observation_from_boxes([square(B), square(A)], target=None, prior=(50.0, 58.0))
    assert make_selector("target").select(covered).index == 1
    beside = observation_from_boxes([square(B), square(C)], target=None, prior=(50.0, 50.0))
    sel = make_selector("target").select(beside)
    assert sel.index == 1 and sel.info["rule"] == "nearest_to_hidden_target"
